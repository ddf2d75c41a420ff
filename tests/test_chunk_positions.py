"""`experiments/chunk_positions.py`'s per-position errors against values worked out by hand."""

import numpy as np
from experiment_helpers import load_experiment


def test_position_errors_average_over_live_calls_only():
    probe = load_experiment("chunk_positions")
    policy = np.zeros((1, 3, 2, 7), np.float32)  # 1 seed, 3 calls, H = 2
    expert = np.zeros_like(policy)
    policy[0, 0, 1, :3] = 0.3  # call 0, position 1: |Δ| 0.3 on each of x, y, z
    policy[0, 1, 0, 5] = -0.2  # call 1, position 0: yaw off by 0.2
    policy[0, :, :, 6] = 1.0
    expert[0, :, :, 6] = 1.0
    expert[0, 1, 1, 6] = -1.0  # call 1, position 1: the gripper's sign disagrees
    policy[0, 2] = 9.0  # call 2 came after the success: not counted
    live = np.array([[True, True, False]])
    errors = probe.position_errors(policy, expert, live)
    assert errors["calls"] == 2
    np.testing.assert_allclose(errors["xyz_abs_error"], [0.0, 0.15], rtol=1e-6)
    np.testing.assert_allclose(errors["xyz_abs_label"], [0.0, 0.0])
    np.testing.assert_allclose(errors["yaw_abs_error"], [0.1, 0.0], rtol=1e-6)
    np.testing.assert_allclose(errors["gripper_sign_disagreement"], [0.0, 0.5])
