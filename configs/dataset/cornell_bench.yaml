# Throughput measurement: 256x256, one method, 4 views x 2 frames (docs/training-data.md).
#   torch-restcv dataset configs/dataset/cornell_bench.yaml
#   torch-restcv dataset configs/dataset/cornell_bench.yaml --ray-address local --set output.dir=out/dataset/bench_ray
scenes: [builtin:cornell_box]
render: {width: 256, height: 256, max_depth: 6, spp: 1}
methods: [pt]
seeds: [0]
camera: {mode: random, count: 4, frames: 2}
reference: {kind: none}
output: {dir: out/dataset/bench}
