# Tracked robot with four independently articulated flippers (docs 000 and 002: the NIFTi /
# TRADR BlueBotics UGV). base_link: centre of the main tracks' axles, x forward, y left, z up.
# Geometry (metres): main tracks 0.7 m long over the wheels (axles at x = +-0.25, wheel radius
# 0.1 m), 0.1 m wide (doc 002 sec. 3.1: "the width of a main track ... 10 cm"), their outer
# edges 0.5 m apart (doc 002: 50 cm between the flippers); flippers 0.3 m from pivot to tip,
# tapering from 0.1 m to 0.05 m radius, outboard of the tracks (whole robot 0.6 m wide, doc 002
# sec. 6.2). Body box between the tracks. Total 25 kg.
# Flipper angle = rotation about base_link +y through the pivot (right-hand rule), 0 = aligned
# with the main track and pointing outward; so a front flipper at -45 deg and a hind flipper at
# +45 deg both point up, as in doc 002 Table 2.1.
schema_version: 1
name: tracked_flippers
description: Tracked robot (two main tracks, four independently articulated flippers), NIFTi-like.
source: "doc 000 sec. III-B1 (mass points, flippers fixed at measured angles); doc 002 sec. 2.1-2.2, Table 2.1"
spacing: 0.1
dimensions: {body_length: 0.7, body_width: 0.5, flipper_length: 0.3, track_width: 0.1, wheel_radius: 0.1, overall_width: 0.6}
joints:
  - {name: flipper_front_left,  parent: null, pivot: [0.25,  0.2775, 0.0], axis: [0, 1, 0], limits_deg: [-180, 180]}
  - {name: flipper_front_right, parent: null, pivot: [0.25, -0.2775, 0.0], axis: [0, 1, 0], limits_deg: [-180, 180]}
  - {name: flipper_rear_left,   parent: null, pivot: [-0.25,  0.2775, 0.0], axis: [0, 1, 0], limits_deg: [-180, 180]}
  - {name: flipper_rear_right,  parent: null, pivot: [-0.25, -0.2775, 0.0], axis: [0, 1, 0], limits_deg: [-180, 180]}
parts:
  - {name: body_bottom, mass: 8.5, shape: rect, x: [-0.35, 0.35], y: [-0.15, 0.15], z: -0.05}
  - {name: body_top,    mass: 8.5, shape: rect, x: [-0.35, 0.35], y: [-0.15, 0.15], z: 0.2}
  - name: track_left
    mass: 2.5
    shape: polyline_xz
    xz: [{arc: {center: [-0.25, 0.0], radius: 0.1, from_deg: 180, to_deg: 270}}, [0.25, -0.1],
         {arc: {center: [0.25, 0.0], radius: 0.1, from_deg: 270, to_deg: 360}}]
    y: [0.15, 0.245]
  - name: track_right
    mass: 2.5
    shape: polyline_xz
    xz: [{arc: {center: [-0.25, 0.0], radius: 0.1, from_deg: 180, to_deg: 270}}, [0.25, -0.1],
         {arc: {center: [0.25, 0.0], radius: 0.1, from_deg: 270, to_deg: 360}}]
    y: [-0.245, -0.15]
  - name: flipper_front_left
    mass: 0.75
    joint: flipper_front_left
    shape: polyline_xz
    xz: [[0.25, -0.1], [0.55, -0.05], {arc: {center: [0.55, 0.0], radius: 0.05, from_deg: -90, to_deg: 90}}, [0.25, 0.1]]
    y: [0.255, 0.3]
  - name: flipper_front_right
    mass: 0.75
    joint: flipper_front_right
    shape: polyline_xz
    xz: [[0.25, -0.1], [0.55, -0.05], {arc: {center: [0.55, 0.0], radius: 0.05, from_deg: -90, to_deg: 90}}, [0.25, 0.1]]
    y: [-0.3, -0.255]
  - name: flipper_rear_left
    mass: 0.75
    joint: flipper_rear_left
    shape: polyline_xz
    xz: [[-0.25, -0.1], [-0.55, -0.05], {arc: {center: [-0.55, 0.0], radius: 0.05, from_deg: 270, to_deg: 90}}, [-0.25, 0.1]]
    y: [0.255, 0.3]
  - name: flipper_rear_right
    mass: 0.75
    joint: flipper_rear_right
    shape: polyline_xz
    xz: [[-0.25, -0.1], [-0.55, -0.05], {arc: {center: [-0.55, 0.0], radius: 0.05, from_deg: 270, to_deg: 90}}, [-0.25, 0.1]]
    y: [-0.3, -0.255]
contact_parts: [track_left, track_right, flipper_front_left, flipper_front_right, flipper_rear_left, flipper_rear_right]
# doc 002 Table 2.1 (every mode is laterally symmetric: left and right flippers share the angle)
modes:
  - name: unstable_terrain
    number: 1
    usage: unstable terrain with holes
    angles_deg: {flipper_front_left: 0, flipper_front_right: 0, flipper_rear_left: 0, flipper_rear_right: 0}
  - name: compact
    number: 2
    usage: compact for the best lidar view
    angles_deg: {flipper_front_left: -165, flipper_front_right: -165, flipper_rear_left: 115, flipper_rear_right: 115}
  - name: front_obstacle
    number: 3
    usage: front obstacle
    angles_deg: {flipper_front_left: -45, flipper_front_right: -45, flipper_rear_left: 10, flipper_rear_right: 10}
  - name: back_obstacle
    number: 4
    usage: back obstacle (mode 3 reversed)
    angles_deg: {flipper_front_left: -10, flipper_front_right: -10, flipper_rear_left: 45, flipper_rear_right: 45}
  - name: edge_traversing
    number: 5
    usage: edge (peak) traversing
    angles_deg: {flipper_front_left: 40, flipper_front_right: 40, flipper_rear_left: -40, flipper_rear_right: -40}
default_mode: unstable_terrain
