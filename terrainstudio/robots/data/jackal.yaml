# Small skid-steer wheeled robot, Clearpath Jackal-like. Published figures (Clearpath spec sheet):
# 508 x 430 x 250 mm overall, 17 kg. Geometry of jackal_description's URDF: wheelbase 0.262 m,
# track 0.37559 m, wheel radius 0.098 m, wheel width 0.04 m, wheel axles 0.0345 m above base_link,
# chassis box 0.420 x 0.310 x 0.184 m from base_link up (its centre at z = 0.092), 0.477 kg a wheel.
# base_link as in the URDF (x forward, y left, z up; the ground is 0.0635 m below it). No joints:
# each wheel is rigid mass points, the lower half of its tyre (3/4 of its mass) and its contact
# line at the bottom (1/4), which the resampled arc may miss. Contacts: the wheels.
schema_version: 1
name: jackal
description: Small skid-steer wheeled robot (four wheels, no suspension), Clearpath Jackal-like.
source: "Clearpath Jackal spec sheet (508 x 430 x 250 mm, 17 kg); jackal_description URDF (wheelbase 0.262, track 0.37559, wheel radius 0.098)"
spacing: 0.05
dimensions: {overall_length: 0.508, overall_width: 0.43, overall_height: 0.25, wheelbase: 0.262, track: 0.37559, wheel_radius: 0.098, wheel_width: 0.04, chassis_length: 0.42, chassis_width: 0.31, chassis_height: 0.184, mass: 17.0}
parts:
  - {name: body_bottom, mass: 7.546, shape: rect, x: [-0.21, 0.21], y: [-0.155, 0.155], z: 0.0}
  - {name: body_top,    mass: 7.546, shape: rect, x: [-0.21, 0.21], y: [-0.155, 0.155], z: 0.184}
  - {name: wheel_front_left, mass: 0.35775, shape: polyline_xz, xz: [{arc: {center: [0.131, 0.0345], radius: 0.098, from_deg: 180, to_deg: 360}}], y: [0.167795, 0.207795]}
  - {name: wheel_front_left_patch, mass: 0.11925, shape: line, from: [0.131, 0.167795, -0.0635], to: [0.131, 0.207795, -0.0635]}
  - {name: wheel_front_right, mass: 0.35775, shape: polyline_xz, xz: [{arc: {center: [0.131, 0.0345], radius: 0.098, from_deg: 180, to_deg: 360}}], y: [-0.207795, -0.167795]}
  - {name: wheel_front_right_patch, mass: 0.11925, shape: line, from: [0.131, -0.207795, -0.0635], to: [0.131, -0.167795, -0.0635]}
  - {name: wheel_rear_left, mass: 0.35775, shape: polyline_xz, xz: [{arc: {center: [-0.131, 0.0345], radius: 0.098, from_deg: 180, to_deg: 360}}], y: [0.167795, 0.207795]}
  - {name: wheel_rear_left_patch, mass: 0.11925, shape: line, from: [-0.131, 0.167795, -0.0635], to: [-0.131, 0.207795, -0.0635]}
  - {name: wheel_rear_right, mass: 0.35775, shape: polyline_xz, xz: [{arc: {center: [-0.131, 0.0345], radius: 0.098, from_deg: 180, to_deg: 360}}], y: [-0.207795, -0.167795]}
  - {name: wheel_rear_right_patch, mass: 0.11925, shape: line, from: [-0.131, -0.207795, -0.0635], to: [-0.131, -0.167795, -0.0635]}
contact_parts: [wheel_front_left, wheel_front_left_patch, wheel_front_right, wheel_front_right_patch, wheel_rear_left, wheel_rear_left_patch, wheel_rear_right, wheel_rear_right_patch]
