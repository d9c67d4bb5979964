# Direct light only: pt at max_depth 2 (1..64 spp) against ReSTIR DI and its control variate.
#   torch-restcv bench configs/bench/di.yaml
description: "Direct light (max_depth 2): pt 1-64 spp vs restir_di vs restcv_di on veach-mis and veach-mis-colorized (128 px)."
seed: 0
torch_threads: 1   # robust timings on 2 shared cores (two busy OpenMP threads stall under contention); --set torch_threads=0 for torch's default
defaults: {resolution: 128, max_depth: 2, frames: 4, warmup: 4}
reference: {spp: 1024}
mitsuba: {enabled: true, repeats: 3}
entries:
  - {scene: ../../../shared/scenes/veach-mis/scene_tess.xml, label: veach-mis, methods: &methods [
      {method: pt, spp: [1, 2, 4, 8, 16, 32, 64]}, {method: restir_di}, {method: restcv_di}]}
  - {scene: ../../../shared/scenes/veach-mis-colorized/scene_tess.xml, label: veach-mis-colorized, methods: *methods}
quick: {resolution: 32, frames: 2, warmup: 2, reference_spp: 256, max_spp: 64, mitsuba_repeats: 1}
