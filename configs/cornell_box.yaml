# The README's main job: the built-in Cornell box, path traced, written to out/ as EXR + PNG.
scene: builtin:cornell_box
render:
  method: pt
  width: 256
  height: 256
  spp: 64
  max_depth: 8
  seed: 0
  device: cpu
frames: 1
reference_spp: 4096
output:
  dir: out
  name: "cornell_box_{method}_{frame:04d}"
  exr: true
  png: true
