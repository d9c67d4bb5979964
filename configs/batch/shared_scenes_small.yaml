# All six shared scenes x {pt, restir_pt, restcv} at a small size: 18 jobs.
#   torch-restcv render configs/batch/shared_scenes_small.yaml --dry-run
# pt renders 16 spp in one frame; the reuse methods render a 4-frame sequence at 1 spp (the output of
# each frame is written; the last one carries 3 frames of temporal history).
scene: builtin:cornell_box
render: {method: pt, width: 96, height: 64, spp: 1, max_depth: 8}
frames: 1
output: {dir: out/batch_shared, exr: true, png: true}
matrix:
  scene:
    - ../../../shared/scenes/cornell-box/scene.xml
    - ../../../shared/scenes/veach-mis/scene_tess.xml
    - ../../../shared/scenes/veach-mis-colorized/scene_tess.xml
    - ../../../shared/scenes/veach-ajar/scene.xml
    - ../../../shared/scenes/staircase/scene.xml
    - ../../../shared/scenes/bathroom/scene.xml
jobs:
  - {render: {method: pt, spp: 16}}
  - {render: {method: restir_pt}, frames: 4}
  - {render: {method: restcv}, frames: 4}
batch:
  template: "{scene}/{method}/{frame:04d}"
  contact_sheet: true
