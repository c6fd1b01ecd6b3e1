"""Shared settings of the control tests (imported as ``control_helpers``, like robot_helpers)."""

#: the default two_link experiment, small: 2 runs over both windows ([0, 1) and [1, 4))
TINY = [
    "+experiment=two_link",
    "runs=2",
    "sim.horizon=1.03",
    "output.figures=false",
    "bound.test_points=50",
    "data.num_points=100",
    "progress=false",
]
