# Larger skid-steer wheeled robot, Clearpath Husky-like. Published figures (Clearpath spec sheet):
# 990 x 670 x 390 mm overall, 50 kg, 130 mm ground clearance. Geometry of husky_description's
# URDF: wheelbase 0.512 m, track 0.5708 m, wheel radius 0.1651 m, wheel width 0.1143 m, wheel axles
# 0.03282 m above base_link, 2.637 kg a wheel. base_link as in the URDF (x forward, y left, z up;
# the ground 0.13228 m below it); the chassis between the wheels (inner wheel faces at
# y = +-0.228) from base_link (130 mm clearance) to the top plate (390 mm overall height), bumper
# to bumper 0.9874 m. No joints: each wheel is rigid mass points, the lower half of its tyre (3/4 of its mass)
# and its contact line at the bottom (1/4). Contacts: the wheels.
schema_version: 1
name: husky
description: Skid-steer wheeled robot (four wheels, no suspension), Clearpath Husky-like.
source: "Clearpath Husky spec sheet (990 x 670 x 390 mm, 50 kg, 130 mm clearance); husky_description URDF (wheelbase 0.512, track 0.5708, wheel radius 0.1651)"
spacing: 0.05
dimensions: {overall_length: 0.99, overall_width: 0.67, overall_height: 0.39, wheelbase: 0.512, track: 0.5708, wheel_radius: 0.1651, wheel_width: 0.1143, ground_clearance: 0.13, mass: 50.0}
parts:
  - {name: body_bottom, mass: 19.726, shape: rect, x: [-0.4937, 0.4937], y: [-0.22, 0.22], z: 0.0}
  - {name: body_top,    mass: 19.726, shape: rect, x: [-0.4937, 0.4937], y: [-0.22, 0.22], z: 0.25772}
  - {name: wheel_front_left, mass: 1.97775, shape: polyline_xz, xz: [{arc: {center: [0.256, 0.03282], radius: 0.1651, from_deg: 180, to_deg: 360}}], y: [0.22825, 0.34255]}
  - {name: wheel_front_left_patch, mass: 0.65925, shape: line, from: [0.256, 0.22825, -0.13228], to: [0.256, 0.34255, -0.13228]}
  - {name: wheel_front_right, mass: 1.97775, shape: polyline_xz, xz: [{arc: {center: [0.256, 0.03282], radius: 0.1651, from_deg: 180, to_deg: 360}}], y: [-0.34255, -0.22825]}
  - {name: wheel_front_right_patch, mass: 0.65925, shape: line, from: [0.256, -0.34255, -0.13228], to: [0.256, -0.22825, -0.13228]}
  - {name: wheel_rear_left, mass: 1.97775, shape: polyline_xz, xz: [{arc: {center: [-0.256, 0.03282], radius: 0.1651, from_deg: 180, to_deg: 360}}], y: [0.22825, 0.34255]}
  - {name: wheel_rear_left_patch, mass: 0.65925, shape: line, from: [-0.256, 0.22825, -0.13228], to: [-0.256, 0.34255, -0.13228]}
  - {name: wheel_rear_right, mass: 1.97775, shape: polyline_xz, xz: [{arc: {center: [-0.256, 0.03282], radius: 0.1651, from_deg: 180, to_deg: 360}}], y: [-0.34255, -0.22825]}
  - {name: wheel_rear_right_patch, mass: 0.65925, shape: line, from: [-0.256, -0.34255, -0.13228], to: [-0.256, -0.22825, -0.13228]}
contact_parts: [wheel_front_left, wheel_front_left_patch, wheel_front_right, wheel_front_right_patch, wheel_rear_left, wheel_rear_left_patch, wheel_rear_right, wheel_rear_right_patch]
