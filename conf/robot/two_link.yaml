# The paper's arm: unit masses and lengths, uniform rods, g = 9.81 (Murray, Li, Sastry).
_target_: ptsf_torch.dynamics.robots.TwoLinkArm
masses: [1.0, 1.0]
lengths: [1.0, 1.0]
com: null        # null: mid-link
inertias: null   # null: m l^2 / 12
gravity: 9.81
