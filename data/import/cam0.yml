%YAML 1.2
---
camera_name: cam0
image_width: 960
image_height: 540
camera_matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 700., 0., 479.5, 0., 700., 269.5, 0., 0., 1. ]
distortion_coefficients: !!opencv-matrix
   rows: 1
   cols: 5
   dt: d
   data: [ 0., 0., 0., 0., 0. ]
w_T_camera: !!opencv-matrix
   rows: 4
   cols: 4
   dt: d
   data: [ -0.17047399412344177, -0.12045394377509008,
       0.97797211859880173, -2.0007900573750534, 0.0033940522800808559,
       -0.99256605425409827, -0.12165980581757947, 0.69832409724996269,
       0.98535633033777237, -0.017420544523019336, 0.16961552668255547,
       -0.34919402639139707, 0., 0., 0., 1. ]
