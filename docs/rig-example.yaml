# Example rig file for `thermocal acquire --rig docs/rig-example.yaml -o DIR`.
# CAN settings are read by acquisition/recorder.py (load_rig); sections used by
# other tools (chamber, safety, operator, ...) may live in the same file and are
# ignored by the recorder.

# Any python-can interface: socketcan, pcan, kvaser, vector, ixxat, slcan, virtual, ...
interface: virtual
channel: rig0            # e.g. can0 (socketcan), PCAN_USBBUS1 (pcan), 0 (kvaser/vector)
bitrate: 1000000         # passed to can.Bus for real adapters (ignored on virtual)
bus_kwargs: {}           # any further can.Bus keyword arguments (e.g. app_name for vector)
dbc: null                # default: the packaged acquisition/thermocal.dbc

# node id (low 4 bits of the arbitration id, 0..15) -> unit serial; a list
# [U001, U002] means nodes 0, 1; list items may be {id: U009, node: 9}.
# Listed units that never send are flagged silent.
units:
  0: U001
  1: U002
  2: U003
  3: U004

# Optional: DroneCAN nodes on the same bus (GPS/compass modules, IMU nodes), recorded
# beside the DBC units from RawIMU, MagneticFieldStrength2 and device.Temperature;
# node id -> unit serial; unlisted nodes are asked uavcan.protocol.GetNodeInfo and named
# from their name + unique id (no answer: dronecan-node<id>).
# See docs/flight-controller-logs.md.
# dronecan:
#   nodes: {12: GPS-0012, 13: IMU-0013}
#   ask_node_info: true    # local_node_id: 127, info_timeout_s: 0.5, info_tries: 3

channels: [gyro, accel, mag, temp]   # what a sample row needs (gyro is required)
raw_log: blf             # raw frames: blf | asc | none
flush_interval_s: 0.5    # chunk files this often (<= 1 s); a crash loses <= flush_interval_s + holdback_s
compact_every: 120       # chunks merged into one segment file every this many flushes
silent_after_s: 1.0      # a unit quiet this long is flagged silent (within 2 s)
min_free_mb: 100         # refuse to start below this; stop cleanly below half of it
holdback_s: 0.1          # how long to wait for late frames of a sample before writing it

# Optional: simulated units on the virtual bus, in the recorder's process
# (remove this section for a real rig). `thermocal acquire --simulate N` sets units.
simulate:
  units: 4               # count (ids from `units` above) or a list of ids
  speed: 1.0             # simulated seconds per wall second
  duration_s: 60
  seed: 0
  rate_hz: 200           # IMU rate of the synthetic samples
  rates: {mag_hz: 100, temp_hz: 10}
  source: synthetic      # or: simulator (acquisition.simulator.simulate_unit with `config:`)
  # dronecan_nodes: 2    # + simulated DroneCAN nodes 10, 11 (or a list of node ids); they
  #                      #   answer GetNodeInfo (`acquire --simulate-dronecan N`)
