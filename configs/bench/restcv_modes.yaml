# ReSTCV ablation: equal-time table of restir_pt / decoupled / stcv / restcv / const_ratio on chromatic
# scenes (coloured lights and walls, where one scalar CV ratio for all channels is weakest), plus the
# reuse-pattern ablation (disk vs four_connected) and the update-rounds ablation (U = 1 vs 5).
# The "ms / restir_pt ms" column of the equal-time table is the overhead of each mode over ReSTIR PT.
#   torch-restcv bench configs/bench/restcv_modes.yaml
description: "ReSTCV modes and ablations on veach-mis-colorized and the chromatic Cornell box (128 px)."
seed: 0
torch_threads: 1   # robust timings on 2 shared cores (two busy OpenMP threads stall under contention); --set torch_threads=0 for torch's default
defaults: {resolution: 128, max_depth: 8, frames: 4, warmup: 4}
reference: {spp: 1024}
mitsuba: {enabled: false}
entries:
  - {scene: ../../../shared/scenes/veach-mis-colorized/scene_tess.xml, label: veach-mis-colorized, methods: &methods [
      {method: pt, spp: [1, 2, 4, 8, 16, 32, 64]},
      {method: restir_pt},
      {method: decoupled},
      {method: stcv},
      {method: restcv, label: restcv},
      {method: const_ratio, label: const_ratio},
      {method: restcv, label: restcv four_connected, render: {pt_reuse: {pattern: four_connected}}},
      {method: restcv, label: restcv U=5, render: {pt_reuse: {spatial_update_rounds: 5}}},
      {method: const_ratio, label: const_ratio U=5, render: {pt_reuse: {spatial_update_rounds: 5}}}]}
  - {scene: "builtin:cornell_box:chromatic", label: cornell-chromatic, methods: *methods}
quick: {resolution: 32, frames: 2, warmup: 2, reference_spp: 256, max_spp: 64}
