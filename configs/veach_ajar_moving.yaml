# A moving-camera sequence of Veach's "ajar door" with ReSTIR PT (temporal + spatial reuse):
#   torch-restcv render configs/veach_ajar_moving.yaml
# The camera dollies 0.3 units sideways and forward over the 8 frames, keeping the scene camera's
# orientation. Paths are relative to this file's folder.
scene: ../../shared/scenes/veach-ajar/scene.xml
scene_params: {resx: 96, resy: 54, spp: 1}
render:
  method: restir_pt
  width: 96
  height: 54
  spp: 1
  max_depth: 8
  seed: 0
  device: cpu
frames: 8
animation:
  camera:
    dolly: {start: [4.054, 1.616, -2.307], end: [3.85, 1.616, -2.08], frames: 8}
output:
  dir: out/veach_ajar_moving
  name: "veach_ajar_{method}_{frame:04d}"
  exr: true
  png: true
