# Default preset: balanced quality and time on a laptop CPU.
# Sections are stage names; each overrides that stage's defaults (see README "Configuration").
sfm: {}
views: {}
depth: {}
fuse: {}
mesh: {}
