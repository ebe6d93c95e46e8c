%YAML:1.0
---
# clampless camera model (OpenCV pinhole + distortion); T_P_C maps camera points into the pallet frame, mm
image_width: 1600
image_height: 1200
camera_matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 5.5555555555555557e+03, 0., 7.9950000000000000e+02, 0.,
       5.5555555555555557e+03, 5.9950000000000000e+02, 0., 0., 1. ]
distortion_coefficients: !!opencv-matrix
   rows: 1
   cols: 8
   dt: d
   data: [ -5.9999999999999998e-02, 1.0000000000000001e-01, 0., 0., 0., 0., 0., 0. ]
T_P_C: !!opencv-matrix
   rows: 4
   cols: 4
   dt: d
   data: [ 1., 0., 0., 175., 0., -1., 0., 130., 0., 0., -1., 1250., 0.,
       0., 0., 1. ]
