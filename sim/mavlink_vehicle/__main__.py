"""``python -m sim.mavlink_vehicle``: see ``sim.mavlink_vehicle.cli``."""

from sim.mavlink_vehicle.cli import main

if __name__ == "__main__":  # not when imported to warm a forked child (sim.prefork)
    raise SystemExit(main())
