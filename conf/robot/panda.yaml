# Franka Emika Panda from pybullet's data package (pybullet_data/franka_panda/panda.urdf), the two
# prismatic finger joints held at 0.02 m (locked_joints: m = 9 -> 7). Frame points: 0..6 = the
# frames of links 1..7, 7 = the grasp target (tip_link). Effort limits 87 Nm (joints 1-4) and 12 Nm
# (joints 5-7).
_target_: ptsf_torch.dynamics.robots.urdf_robot
urdf: pybullet_data:franka_panda/panda.urdf
backend: pinocchio       # pinocchio | autograd
gravity: [0.0, 0.0, -9.81]
tip_link: panda_grasptarget
locked_joints:
  panda_finger_joint1: 0.02
  panda_finger_joint2: 0.02
torque_limits: urdf      # null: qp.u_min/u_max | urdf: +-<limit effort>
