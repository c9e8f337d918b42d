"""Reading robot datasets: RLDS (TFRecord, without TensorFlow) and LeRobot v2.1 / v3.0, standardized into
Episodes in one convention by the rules of lap/data/table.py (entries.yaml), source detection and keep ranges,
forward kinematics for joint-only data, and the `lap inspect` tooling (guess an entry, verify)."""
