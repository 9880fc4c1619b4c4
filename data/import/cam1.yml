%YAML 1.2
---
camera_name: cam1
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
   data: [ 0.17400016488291947, -0.11821441364379133,
       0.97762431180263309, -1.9960557540643209, 0.00014833565357698136,
       -0.99276521686864472, -0.12007165432477167, 0.69771387608496138,
       0.98474561213404288, 0.021037504191519167, -0.17272377601286137,
       0.34981159593040656, 0., 0., 0., 1. ]
