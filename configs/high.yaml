# High preset: full resolution, slower.
base: default
sfm: {}
views: {}
depth: {}
fuse: {}
mesh: {}
