image: office.pgm
mode: trinary
resolution: 0.05
origin: [-0.5, -4.2, 0.0]
negate: 0
occupied_thresh: 0.65
free_thresh: 0.196
start: [2.0, 0.8]
doors:
- [2.6, 1.7, 0.9, true]
- [5.0, 1.7, 0.8, true]
- [10.4, 1.7, 1.0, true]
- [3.5, -0.1, 0.9, true]
- [8.4, -0.1, 1.0, true]
- [11.0, -0.1, 0.8, true]
