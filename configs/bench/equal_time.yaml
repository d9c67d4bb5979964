# Equal-time preset: the two headline reuse methods (restir_pt, restcv) against pt's 1..64 spp curve on the
# shared scenes at 128 px (longer side); the same scenes, settings and cached references as full.yaml,
# without its other CV modes and the Mitsuba baseline (about 60 % of its time).
#   torch-restcv bench configs/bench/equal_time.yaml --set 'entries.*.render.threads=1'
description: "Equal time on cornell-box, veach-ajar, veach-mis, bathroom (128 px): pt 1-64 spp vs restir_pt, restcv."
seed: 0
torch_threads: 1
defaults: {resolution: 128, max_depth: 8, frames: 4, warmup: 4}
reference: {spp: 1024}
mitsuba: {enabled: false}
entries:
  - {scene: ../../../shared/scenes/cornell-box/scene.xml, label: cornell-box, methods: &methods [
      {method: pt, spp: [1, 2, 4, 8, 16, 32, 64]}, {method: restir_pt}, {method: restcv}]}
  - {scene: ../../../shared/scenes/veach-ajar/scene.xml, label: veach-ajar, methods: *methods}
  - {scene: ../../../shared/scenes/veach-mis/scene_tess.xml, label: veach-mis, methods: *methods}
  - {scene: ../../../shared/scenes/bathroom/scene.xml, label: bathroom, methods: *methods}
quick: {resolution: 32, frames: 2, warmup: 2, reference_spp: 256, max_spp: 64, mitsuba_repeats: 1}
