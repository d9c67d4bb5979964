# All six shared scenes, path traced at a small size: one job per scene.
# torch-restcv render configs/batch/shared_scenes_small.yaml --dry-run
# (restir_pt / restcv join the method list as those methods land.)
scene: builtin:cornell_box
render: {method: pt, width: 96, height: 64, spp: 16, max_depth: 8}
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
  render.method: [pt]
batch:
  template: "{scene}/{method}/{frame:04d}"
  contact_sheet: true
