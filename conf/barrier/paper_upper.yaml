# The two upper half-planes of the paper's safe set: q1 <= pi/2 and q1 + q2 <= pi/2 (a wedge).
# The rows are linearly independent, so A = N g(x) has full rank and the QP of eq. (13) is always
# feasible without input bounds (the paper's four rows come in opposite pairs; see
# experiment/integrator3.yaml for what that does at order n = 3).
_target_: ptsf_torch.safety.LinearBarrier
normals: [[-1.0, 0.0], [-1.0, -1.0]]
offsets: [1.5707963267948966, 1.5707963267948966]
names: ["q1<=pi/2", "q1+q2<=pi/2"]
