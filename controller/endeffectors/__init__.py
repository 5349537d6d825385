"""End-effectors (branch gripper, tomato gripper) on a CAN bus: DBC messages, bus wrapper, client."""
