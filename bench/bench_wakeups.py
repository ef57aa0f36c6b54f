"""What a sleep and a wake-up cost in CPU on this machine, and what that does to recording.
Not a test; prints a table.

    .venv/bin/python bench/bench_wakeups.py [--iterations 200]

For each pause between iterations (0, 1, 5, 20, 60 ms: a stepped mission's tick is 60-80 ms),
the CPU time of the whole process (all threads, ``getrusage``) per iteration of:

- ``work``: four small ``json.dumps``, then the pause (``time.sleep``);
- ``hand-off``: the same, and a notify to a thread that waits on a condition;
- ``record, linger L``: four records (a robot's fix, waypoint, deposit and decision) into a
  :class:`runtime.recording.Recorder` with its MCAP sink at linger ``L`` (the default of a
  live sink, ``runtime.sinks.DEFAULT_LINGER_S``, and the recorder's, ``BATCH_LINGER_S``).

The work is the same at every pause, so what grows with the pause is the cost of sleeping
and waking.
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from protocol.records import (  # noqa: E402
    DecisionRecord,
    DepositRecord,
    FixRecord,
    MissionRecord,
    WaypointRecord,
)
from runtime.recording import Recorder  # noqa: E402
from runtime.sinks import BATCH_LINGER_S, DEFAULT_LINGER_S  # noqa: E402

PAUSES_S = (0.0, 0.001, 0.005, 0.02, 0.06)


def cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def per_iteration_ms(step, pause_s: float, n: int) -> float:
    step()  # warm
    c0 = cpu_s()
    for _ in range(n):
        step()
        if pause_s:
            time.sleep(pause_s)
    return (cpu_s() - c0) / n * 1e3


def robot_records() -> list[tuple[str, object]]:
    fix = FixRecord(robot_id="r1", x_m=105.0, y_m=215.0, depth_m=0.0, accuracy_m=0.5,
                    age_s=0.1, source="sim", trusted=True)
    waypoint = WaypointRecord(robot_id="r1", step=7, state="search", cell_i=5, cell_j=10,
                              x_m=110.0, y_m=210.0)
    deposit = DepositRecord(robot_id="r1", step=7, cell_i=5, cell_j=10, k=1.0)
    decision = DecisionRecord(robot_id="r1", step=7, law="global", cell_i=5, cell_j=10,
                              p_local=[0.0] * 9, p_global=[1.0] * 9, chosen=4)
    return [("/robot/r1/fix", fix), ("/robot/r1/waypoint", waypoint),
            ("/robot/r1/deposit", deposit), ("/robot/r1/decision", decision)]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--iterations", type=int, default=200)
    args = p.parse_args()
    docs = [{"robot_id": "r1", "step": i, "x_m": 1.5 * i, "p_local": [0.0] * 9} for i in range(4)]

    def work() -> None:
        for d in docs:
            json.dumps(d)

    cond = threading.Condition()
    queue: list[int] = []

    def waiter() -> None:
        while True:
            with cond:
                while not queue:
                    cond.wait(0.5)
                queue.clear()

    threading.Thread(target=waiter, daemon=True).start()

    def hand_off() -> None:
        work()
        with cond:
            queue.append(1)
            cond.notify()

    rows = {"work": work, "hand-off": hand_off}
    recorders = []
    records = robot_records()
    tmp = Path(tempfile.mkdtemp(prefix="bench-wakeups-"))
    for linger in (DEFAULT_LINGER_S, BATCH_LINGER_S):
        rec = Recorder(tmp / f"linger-{linger}.mcap", linger_s=linger)
        rec.record("/robot/r1/mission", MissionRecord(process="robot", process_id="r1",
                                                      mission="bench", mission_config={},
                                                      started_unix_s=time.time()))
        recorders.append(rec)

        def record(rec: Recorder = rec) -> None:
            for topic, message in records:
                rec.record(topic, message)  # type: ignore[arg-type]

        rows[f"record, linger {linger:g} s"] = record
    print(f"CPU per iteration, ms ({args.iterations} iterations; pause between iterations):")
    print(f"{'':24}" + "".join(f"{p * 1e3:>9.0f} ms" for p in PAUSES_S))
    for name, step in rows.items():
        cells = [per_iteration_ms(step, pause, args.iterations) for pause in PAUSES_S]
        print(f"{name:24}" + "".join(f"{c:>12.3f}" for c in cells))
    for rec in recorders:
        rec.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
