# Elbow (point 1) and tip (point 2) in the first quadrant: x >= 0 and y >= 0 (forward kinematics).
_target_: ptsf_torch.safety.TaskSpaceBarrier
points: [1, 2]
planes: [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]]
circles: []
