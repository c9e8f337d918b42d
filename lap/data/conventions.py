"""The native action conventions a simulated dataset may record its `action` column in: a closed list, shared by the
recorder (lap/sim/conventions.py writes them), the `sim` config (sim.recording) and the data side (the `sim` table
entry's action_conventions standardize each; the meta/episodes/ column lap/action_convention names one per episode).
This module imports nothing, so lap/config.py can validate params.yaml with it.
"""

from __future__ import annotations

ACTION_CONVENTION = "ee_absolute_base"
"""The recorder's action: absolute grip-site target [x, y, z, axis-angle] in the robot base frame, gripper command."""
ACTION_CONVENTIONS = {
    ACTION_CONVENTION: "absolute target [p, axis-angle of R] in the base frame; gripper -1 open, +1 close",
    "ee_delta_base": "target minus the measured pose at t in the base frame [p - p_t, axis-angle of R R_t^T]; "
    "gripper -1 open, +1 close",
    "ee_delta_ee": "target relative to the measured pose at t in its own (grip site) frame [R_t^T (p - p_t), "
    "axis-angle of R_t^T R]; gripper -1 open, +1 close",
    "ee_absolute_base_grip01": "absolute target in the base frame; gripper 0 open, 1 close",
}
"""Name -> what its `action` column holds; (p, R) is the absolute target the simulator sends, (p_t, R_t) the measured
pose at the step it is sent."""
