# Task-space safe set of the three-link arm (forward kinematics of frame points 1, 2, 3 = elbow,
# wrist, tip; point 0 is the base at the origin):
# - the whole arm above the floor line y = -0.3: h = y_k + 0.3 >= 0 for every frame point (a
#   half-plane is convex and the base lies in it, so the straight links between the points do too);
# - the frame points outside the disc of radius 0.45 around (1.72, 1.52) (the obstacle):
#   h = ||p_k - c||^2 - r^2 >= 0.
# Rows are point-major: p1:plane0, p2:plane0, p3:plane0, p1:circle0, p2:circle0, p3:circle0.
_target_: ptsf_torch.safety.TaskSpaceBarrier
points: [1, 2, 3]
planes: [[0.0, 1.0, 0.0, 0.3]]
circles: [[1.72, 1.52, 0.0, 0.45]]
