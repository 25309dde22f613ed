# Fast preset: small images, for previews and the bundled demo.
base: default
sfm: {}
views: {}
depth: {}
fuse: {}
mesh: {}
