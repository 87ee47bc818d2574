fx: 100.45987693551938
fy: 100.45987693551938
cx: 63.5
cy: 47.5
distortion: []
width: 128
height: 96
