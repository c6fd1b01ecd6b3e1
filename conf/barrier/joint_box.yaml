# Box joint limits lower <= q <= upper.
_target_: ptsf_torch.safety.JointBoxBarrier
lower: [0.0, -1.5707963267948966]
upper: [1.5707963267948966, 1.5707963267948966]
