# The paper's safe set: q1 >= 0, q1 <= pi/2, q1 + q2 >= 0, q1 + q2 <= pi/2.
_target_: ptsf_torch.safety.paper_joint_barrier
