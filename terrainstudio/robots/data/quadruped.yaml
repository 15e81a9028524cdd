# Quadruped with point feet, ANYmal-like (doc 001). base_link at the trunk centre. Legs: HAA
# (hip abduction, about x), HFE (hip flexion, about y), KFE (knee, about y); at zero angles a
# leg hangs straight down. Feet contacts come from recorded kinematics: use
# RobotModel.points_with_feet(foot_positions) or points_at(joint_angles). 30 kg.
schema_version: 1
name: quadruped
description: Point-foot quadruped (ANYmal-like), feet from recorded kinematics.
source: "doc 001 sec. II-A (point feet, foothold projection from joint encoders and kinematics)"
spacing: 0.1
dimensions: {body_length: 0.6, body_width: 0.24, body_height: 0.16}
parts:
  - {name: body_bottom, mass: 10.6, shape: rect, x: [-0.3, 0.3], y: [-0.12, 0.12], z: -0.08}
  - {name: body_top,    mass: 10.6, shape: rect, x: [-0.3, 0.3], y: [-0.12, 0.12], z: 0.08}
legs:
  kind: mammal
  segments: {hip_offset: 0.08, thigh: 0.25, shank: 0.3}
  leg_mass: 2.0
  foot_mass: 0.2
  items:
    - {name: LF, hip: [0.28, 0.1, 0.0]}
    - {name: RF, hip: [0.28, -0.1, 0.0]}
    - {name: LH, hip: [-0.28, 0.1, 0.0]}
    - {name: RH, hip: [-0.28, -0.1, 0.0]}
modes:
  - name: stand
    number: 1
    usage: nominal standing posture (knees bent, front knees backward, hind knees forward)
    angles_deg: {LF_HFE: 30, LF_KFE: -60, RF_HFE: 30, RF_KFE: -60, LH_HFE: -30, LH_KFE: 60, RH_HFE: -30, RH_KFE: 60}
default_mode: stand
