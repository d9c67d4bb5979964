# Small training-data job: 2 Cornell variants x 2 trajectories x 2 seeds x 3 methods, 4 frames each.
#   torch-restcv dataset configs/dataset/cornell_small.yaml
#   torch-restcv dataset configs/dataset/cornell_small.yaml --ray-address local
scenes:
  - builtin:cornell_box
  - builtin:cornell_box:glossy
render: {width: 64, height: 64, max_depth: 6}
methods:
  - pt
  - {method: pt, spp: 4, name: pt4}
  - restir_pt
seeds: [0, 1]
camera: {mode: trajectory, count: 2, frames: 4, strategy: perturb, jitter: 0.05, target_jitter: 0.05}
reference: {kind: spp, spp: 256}
output: {dir: out/dataset/cornell_small, oidn_files: true}
