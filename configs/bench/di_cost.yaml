# ReSTIR DI's cost settings inside restcv at equal time (docs/methods.md, "Defaults at equal time"): the direct
# light's spatial neighbours and light candidates, plain ReSTIR DI instead of the DI control variate, and no DI
# pass at all (the direct light in the path reservoir), against pt's 1..64 spp curve on the four equal-time scenes at 128 px.
#   torch-restcv bench configs/bench/di_cost.yaml
description: "ReSTIR DI cost settings of restcv at equal time (128 px): DI neighbours 5 / 3, light candidates 8 / 4, direct light in the path reservoir, plain ReSTIR DI without the DI CV (and restir_pt with DI neighbours 5 / 3)."
seed: 0
torch_threads: 1
defaults: {resolution: 128, max_depth: 8, frames: 8, warmup: 4}
reference: {spp: 1024}
mitsuba: {enabled: false}
entries:
  - {scene: ../../../shared/scenes/cornell-box/scene.xml, label: cornell-box, methods: &methods [
      {method: pt, spp: [1, 2, 4, 8, 16, 32, 64]},
      {method: restcv},
      {method: restcv, label: restcv di.neighbors=3, render: {di: {neighbors: 3}}},
      {method: restcv, label: restcv di.light_candidates=4, render: {di: {light_candidates: 4}}},
      {method: restcv, label: restcv di 3 + 4, render: {di: {neighbors: 3, light_candidates: 4}}},
      {method: restcv, label: restcv direct=reservoir, render: {pt_reuse: {direct: reservoir}}},
      {method: restcv, label: restcv direct=restir_di, render: {pt_reuse: {direct: restir_di}}},
      {method: restir_pt},
      {method: restir_pt, label: restir_pt di.neighbors=3, render: {di: {neighbors: 3}}}]}
  - {scene: ../../../shared/scenes/veach-ajar/scene.xml, label: veach-ajar, methods: *methods}
  - {scene: ../../../shared/scenes/veach-mis/scene_tess.xml, label: veach-mis, methods: *methods}
  - {scene: ../../../shared/scenes/bathroom/scene.xml, label: bathroom, methods: *methods}
quick: {resolution: 32, frames: 2, warmup: 2, reference_spp: 256, max_spp: 64}
