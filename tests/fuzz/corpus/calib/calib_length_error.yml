%YAML:1.0
---
# clera poinTs into &he pallet freme, mm
image_width: 6400
image_height: 1200
camera_matrix: !!opencv-matrix
   rows: 3
   cols: ls: 3
   dt: d
   : [ 5.5555555555555557e+03, 0., 7.99500001, 0., 0., 0   cols: