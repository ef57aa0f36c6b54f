"""A MAVLink 2 vehicle that answers like ArduPilot Rover (boat frame) or ArduSub, for tests.

It behaves as docs/MAVLINK.md's "ArduPilot as measured" describe SITL (ArduPilot master of 2025-07):

- Ports (``tcpin``, port P): nothing is simulated until P has a client; SITL's further serial
  ports P+2 and P+3 open only then. Each port takes one client at a time (a second connects
  and hears nothing) and a new one after a disconnect, and is a MAVLink channel of its own:
  its own sequence and message rates, answers to the port that asked, texts to all.
- Boot: INITIALISING (Rover; ArduSub reports MAV_STATE_BOOT) for ``--boot-s`` of simulated
  time, with the boot STATUSTEXT burst, then ``--mode`` (MANUAL); the EKF has no absolute
  position for ``--ekf-delay-s`` of simulated time (SITL: about 40 s).
- GUIDED (Rover 15, ArduSub 4) takes SET_POSITION_TARGET_GLOBAL_INT, never acknowledged;
  Rover echoes its target in POSITION_TARGET_GLOBAL_INT. Inside WP_RADIUS (ArduSub:
  WPNAV_RADIUS) it counts the target reached, stops driving and echoes its loiter point.
- Motion: ground velocity follows the demand with a time constant ``--response-s`` (so it
  overshoots); undriven (reached, HOLD, MANUAL, disarmed) it drifts with ``--wind`` and
  ``--current`` (east,north m/s of drift; SITL's motorboat carries both).
- Fence: uploaded with the mission protocol (asks with MISSION_REQUEST like ArduPilot, re-asks
  after 1 s, reads back with MISSION_REQUEST_LIST/MISSION_REQUEST_INT); targets outside it are
  accepted, but Rover's avoidance (AVOID_ENABLE, on by default) stops the boat FENCE_MARGIN
  inside it; a breach while armed switches Rover to FENCE_ACTION's mode (0 report, 1 RTL,
  2 HOLD) with no CRITICAL system status and no breach text (an operator's mode change during
  it says "Manual recovery started"), ArduSub takes no action; FENCE_STATUS (breach_status,
  breach_count since boot, breach_type) is sent while the fence is enabled; arming outside it
  is refused. MAV_CMD_DO_FENCE_ENABLE lasts until a reboot; the FENCE_ENABLE parameter
  persists. HOLD reports system status STANDBY, as Rover does.
- Reboot (MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN or ``reboot``; the command is refused with
  MAV_RESULT_FAILED while armed): boot time restarts (SYSTEM_TIME),
  the sequence number restarts, the boot texts come again (the banner "ArduRover V4.7.0-dev
  (9c2b1e4f)" or "ArduSub ...", "Frame: BOAT", ..., "ArduPilot Ready"; the banner also answers
  every PARAM_REQUEST_LIST, as ArduPilot's does), the fence is enabled again only if
  FENCE_ENABLE is set, message intervals revert to their defaults, the vehicle is disarmed in
  its initial mode. The fence points and parameters persist.
- GCS failsafe on the simulator's own clock: with FS_GCS_ENABLE set and no HEARTBEAT from
  system MAV_GCS_SYSID for FS_GCS_TIMEOUT simulated seconds (after a first one), Rover holds
  (ArduSub with 2 disarms); the heartbeat's system status is CRITICAL while a failsafe lasts.
- Position: Rover's GPS always has a fix. ArduSub's receiver (GPS1_TYPE 1) has one only within
  ``--gps-max-depth-m`` of the surface, and the EKF keeps an absolute position without it for
  ``--dead-reckoning-s`` of simulated time (a DVL-aided sub: ``inf``). With GPS1_TYPE 14
  (MAVLink) its only GPS is GPS_INPUT from a companion computer (the adapter forwarding TRN
  estimates): no absolute position, so no GUIDED and no position targets, until one arrives,
  and none once GPS_INPUT stops for ``GPS_TIMEOUT_S``. EK3_SRC1_POSXY must be 3 (GPS).
- Parameters WP_RADIUS / WPNAV_RADIUS, WP_SPEED, CRUISE_SPEED / WPNAV_SPEED, FENCE_ENABLE,
  FENCE_ACTION, FENCE_MARGIN, FS_GCS_ENABLE, FS_GCS_TIMEOUT, MAV_SYSID, MAV_GCS_SYSID answer
  PARAM_REQUEST_READ (by name or index), PARAM_REQUEST_LIST and PARAM_SET with PARAM_VALUE;
  an unknown name gets no answer, as from ArduPilot. MAV_SYSID applies after a reboot.

Simulated time runs ``--speedup`` times faster than wall time (motion, EKF delay, failsafes,
``time_boot_ms``); telemetry rates stay in wall seconds to spare the test machine.

A vehicle can carry a payload process: a target sensor and a TRN estimator on Zenoh
(``payload``). ``python -m sim.mavlink_vehicle`` runs one vehicle (``cli``: the options and
``--listen``); a control channel on its stdin injects the faults (``control``).

A package rather than ``sim/mavlink_vehicle_*.py`` modules: its files are one vehicle's
concerns, which nothing else uses, so they stand together, and the package keeps the name the
mission runner, the tests and the docs start the vehicle by (``__main__`` is the command).
The concerns are mixins of one :class:`Simulator`, because, as in ArduPilot, its modes,
fence and failsafes all read and change one vehicle's mode, arming and target; each mixin
builds on the ones it calls, and the state they share is declared once, in ``state``:

- ``config``: :class:`VehicleConfig`, the options typed, with their defaults.
- ``state``: the shared state, the two clocks, the channels, sending and receiving (a message
  received goes to the ``on_<message>`` method of the concern that handles it).
- ``boot``: power-on and reboot, the banner, the parameters.
- ``mission_protocol``: the fence's upload and download over the mission protocol (the
  upload in progress is state: ``state.Upload``).
- ``motion``: driving and drift, the fence's area and Rover's avoidance, mode changes, the
  fence breach and the GCS failsafe.
- ``commands``: what a GCS commands: COMMAND_LONG, SET_MODE, arming, message rates, GUIDED
  position targets, GPS_INPUT.
- ``telemetry``: HEARTBEAT and the streamed messages.
- ``control``: the control channel's commands.
- ``simulator``: :class:`Simulator`, the concerns together, its state at power-on, its loop.
- ``navigation``: where the EKF's position comes from (``Navigation``).
- ``payload``: the target sensor's process (``Payload``) and the TRN estimator
  (``TrnEstimator``).
- ``cli``: ``parse_args`` and ``main``.
"""

from sim.mavlink_vehicle.config import VehicleConfig
from sim.mavlink_vehicle.simulator import Simulator

__all__ = ["Simulator", "VehicleConfig"]
