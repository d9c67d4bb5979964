# Scaling: frame time against resolution (64^2..512^2), triangle count (36 .. bathroom) and the number
# of emissive triangles (a generated floor under a grid of 1 / 100 / 10k small emissive quads), with
# the slope of a log-log fit (1: linear; 0: flat).
#   torch-restcv bench configs/bench/scaling.yaml
description: "Frame time vs resolution, triangles and emitters (log-log slopes)."
seed: 0
torch_threads: 1   # robust timings on 2 shared cores (two busy OpenMP threads stall under contention); --set torch_threads=0 for torch's default
scaling:
  frames: 2
  warmup: 1
  max_depth: 8
  resolution:
    scene: builtin:cornell_box
    sizes: [64, 128, 256, 512]
    methods: [{method: pt}, {method: restir_pt}]
  triangles:
    resolution: 128
    scenes:
      - builtin:cornell_box
      - ../../../shared/scenes/veach-mis/scene_tess.xml
      - ../../../shared/scenes/veach-mis-colorized/scene_tess.xml
      - ../../../shared/scenes/staircase/scene.xml
      - ../../../shared/scenes/veach-ajar/scene.xml
      - ../../../shared/scenes/bathroom/scene.xml
    methods: [{method: pt}, {method: restir_pt}]
  emitters:
    counts: [1, 100, 10000]
    resolution: 128
    methods: [{method: pt}, {method: restir_di, render: {max_depth: 2}}, {method: restir_pt}]
quick: {resolution: 32, max_emitters: 100}
