# The spatial reuse radius at equal time (docs/methods.md, "Spatial reuse radius"): restir_pt and restcv with
# the release's radii (path reuse 20 px, ReSTIR DI 30 px, tuned at 1080p) beside the defaults (3 px and 5 px),
# against pt's 1..64 spp curve on the four equal-time scenes at 128 px, as configs/bench/equal_time.yaml.
#   torch-restcv bench configs/bench/radius.yaml --set 'entries.*.render.threads=1'
description: "Spatial reuse radius at equal time (128 px): the release's 20 / 30 px against the defaults 3 / 5 px."
seed: 0
torch_threads: 1
defaults: {resolution: 128, max_depth: 8, frames: 4, warmup: 4}
reference: {spp: 1024}
mitsuba: {enabled: false}
entries:
  - {scene: ../../../shared/scenes/cornell-box/scene.xml, label: cornell-box, methods: &methods [
      {method: pt, spp: [1, 2, 4, 8, 16, 32, 64]},
      {method: restir_pt, label: restir_pt radius 20/30, render: {pt_reuse: {radius: 20}, di: {radius: 30}}},
      {method: restir_pt},
      {method: restcv, label: restcv radius 20/30, render: {pt_reuse: {radius: 20}, di: {radius: 30}}},
      {method: restcv}]}
  - {scene: ../../../shared/scenes/veach-ajar/scene.xml, label: veach-ajar, methods: *methods}
  - {scene: ../../../shared/scenes/veach-mis/scene_tess.xml, label: veach-mis, methods: *methods}
  - {scene: ../../../shared/scenes/bathroom/scene.xml, label: bathroom, methods: *methods}
quick: {resolution: 32, frames: 2, warmup: 2, reference_spp: 256, max_spp: 64}
