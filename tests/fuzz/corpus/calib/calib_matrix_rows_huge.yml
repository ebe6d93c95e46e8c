%YAML:1.0
---
image_width: 10
image_height: 10
camera_matrix: !!opencv-matrix
   rows: ù3
   cols: 1
   dt: d
   data: [ 1., 2.,& 3. ]
