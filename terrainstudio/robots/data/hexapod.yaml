# Small hexapod crawling robot (doc 003: six legs, three joints each, attached to the trunk).
# base_link at the trunk centre. Legs: coxa (about z), femur and tibia (horizontal axes
# perpendicular to the leg, positive lifts); at zero angles a leg points straight out.
# About 2.4 kg (a low-cost PhantomX-class crawler).
schema_version: 1
name: hexapod
description: Six-legged crawling robot with three joints per leg.
source: "doc 003 sec. IV-A (hexapod crawling robot, six legs with three joints each)"
spacing: 0.04
dimensions: {body_length: 0.26, body_width: 0.14}
parts:
  - {name: body_bottom, mass: 0.9, shape: rect, x: [-0.13, 0.13], y: [-0.07, 0.07], z: -0.02}
  - {name: body_top,    mass: 0.9, shape: rect, x: [-0.13, 0.13], y: [-0.07, 0.07], z: 0.03}
legs:
  kind: insect
  segments: {coxa: 0.05, femur: 0.07, tibia: 0.12}
  leg_mass: 0.08
  foot_mass: 0.02
  items:
    - {name: L1, hip: [0.12, 0.06, 0.0], yaw_deg: 45}
    - {name: L2, hip: [0.0, 0.08, 0.0], yaw_deg: 90}
    - {name: L3, hip: [-0.12, 0.06, 0.0], yaw_deg: 135}
    - {name: R1, hip: [0.12, -0.06, 0.0], yaw_deg: -45}
    - {name: R2, hip: [0.0, -0.08, 0.0], yaw_deg: -90}
    - {name: R3, hip: [-0.12, -0.06, 0.0], yaw_deg: -135}
modes:
  - name: stand
    number: 1
    usage: nominal crawling posture (femur up 17 deg, tibia down)
    angles_deg: {L1_femur: 17, L1_tibia: -103, L2_femur: 17, L2_tibia: -103, L3_femur: 17, L3_tibia: -103,
                 R1_femur: 17, R1_tibia: -103, R2_femur: 17, R2_tibia: -103, R3_femur: 17, R3_tibia: -103}
default_mode: stand
