# Smoke preset (`torch-restcv bench --quick`): under 5 minutes on 2 CPU cores.
# Cornell box 64x64: pt's equal-time curve (1..16 spp) against restir_pt and restcv, Mitsuba 3 beside pt,
# and small scaling sweeps. References are cached (~/.cache/torch_restcv/references by default).
description: "Smoke bench: Cornell box 64x64, pt 1-16 spp vs restir_pt vs restcv, Mitsuba 3 baseline, small scaling sweeps."
seed: 0
torch_threads: 1   # steadier timings on a shared 2-core machine (OpenMP spin-waits hurt 2 busy threads)
defaults: {resolution: 64, max_depth: 8, frames: 3, warmup: 2}
reference: {spp: 1024}
mitsuba: {enabled: true, repeats: 3}
entries:
  - scene: builtin:cornell_box
    label: cornell-box
    methods:
      - {method: pt, spp: [1, 2, 4, 8, 16]}
      - {method: restir_pt}
      - {method: restcv}
scaling:
  frames: 2
  warmup: 1
  resolution: {scene: builtin:cornell_box, sizes: [16, 32, 64]}
  emitters: {counts: [1, 100, 1000], resolution: 32}
# --quick applied to this file changes nothing that matters (it is already small).
quick: {resolution: 64, frames: 3, warmup: 2, reference_spp: 1024, max_spp: 16, mitsuba_repeats: 3, max_emitters: 1000}
