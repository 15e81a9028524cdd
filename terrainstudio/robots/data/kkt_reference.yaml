# The 63-point robot of the public KKT-loss reference implementation (doc 000), for comparisons:
# a 0.8 m x 0.6 m grid at 0.1 m, 9 points along x (-0.4 .. 0.4) times 7 along y (-0.3 .. 0.3).
# Our reading of "body rows 0.1 m above the track rows": the two outermost rows along x
# (y = +-0.3 m, 9 points each) are the main tracks at z = -0.1 m; the five inner rows
# (y = -0.2 .. 0.2 m, 45 points) are the body at z = 0.0 m, 0.1 m higher. Equal masses, 25 kg in
# total (the reference gives no masses; the loss scales with mass squared). Use spacing 0.1
# (the default) to get the 63 points.
schema_version: 1
name: kkt_reference
description: 63-point reference robot of the KKT-loss paper's public code (9 x 7 grid at 0.1 m).
source: "doc 000 (reference implementation's hard-coded robot)"
spacing: 0.1
dimensions: {body_length: 0.8, body_width: 0.6}
parts:
  - {name: body,        mass: 17.857142857142858, shape: rect, x: [-0.4, 0.4], y: [-0.2, 0.2], z: 0.0}
  - {name: track_left,  mass: 3.5714285714285716, shape: rect, x: [-0.4, 0.4], y: [0.3, 0.3], z: -0.1}
  - {name: track_right, mass: 3.5714285714285716, shape: rect, x: [-0.4, 0.4], y: [-0.3, -0.3], z: -0.1}
contact_parts: [track_left, track_right]
