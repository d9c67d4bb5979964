# Full preset: the equal-time comparison on the shared scenes at 128 px (longer side), all ReSTIR PT /
# ReSTCV modes against pt's 1..64 spp curve, with Mitsuba 3's path tracer beside pt.
# About 20-30 minutes on 2 CPU cores on a cold reference cache (references are cached afterwards).
#   torch-restcv bench configs/bench/full.yaml
#   torch-restcv bench configs/bench/full.yaml --quick      # the same, shrunk to a smoke run
#   torch-restcv bench configs/bench/full.yaml --set defaults.resolution=256   # bigger
description: "Equal time on cornell-box, veach-ajar, veach-mis, bathroom (128 px): pt 1-64 spp vs restir_pt, decoupled, stcv, restcv, const_ratio; Mitsuba 3 baseline."
seed: 0
torch_threads: 1   # robust timings on 2 shared cores (two busy OpenMP threads stall under contention); --set torch_threads=0 for torch's default
defaults: {resolution: 128, max_depth: 8, frames: 4, warmup: 4}
reference: {spp: 1024}
mitsuba: {enabled: true, repeats: 3}
entries:
  - {scene: ../../../shared/scenes/cornell-box/scene.xml, label: cornell-box, methods: &methods [
      {method: pt, spp: [1, 2, 4, 8, 16, 32, 64]},
      {method: restir_pt}, {method: decoupled}, {method: stcv}, {method: restcv}, {method: const_ratio}]}
  - {scene: ../../../shared/scenes/veach-ajar/scene.xml, label: veach-ajar, methods: *methods}
  - {scene: ../../../shared/scenes/veach-mis/scene_tess.xml, label: veach-mis, methods: *methods}
  - {scene: ../../../shared/scenes/bathroom/scene.xml, label: bathroom, methods: *methods}
quick: {resolution: 32, frames: 2, warmup: 2, reference_spp: 256, max_spp: 64, mitsuba_repeats: 1}
