# Noisebase-layout training data (docs/training-data.md): per sequence and method one Zarr store
# (noisebase/<method>/seq_NNNN.zip) that noisebase's TrainingSampleLoader_v1 reads; references by Mitsuba 3.
#   pip install -e .[noisebase]
#   torch-restcv dataset configs/dataset/cornell_noisebase.yaml
scenes: [builtin:cornell_box, builtin:cornell_box:glossy]
render: {width: 64, height: 64, max_depth: 6}
methods:
  - {method: pt, spp: 4}                     # 4 samples per pixel on the samples axis
  - {method: restir_pt, replicas: 2}          # 2 independent realisations
seeds: [0]
camera: {mode: trajectory, count: 2, frames: 8, strategy: perturb, jitter: 0.05, target_jitter: 0.05}
reference: {kind: mitsuba, spp: 256, passes: 16}
output: {dir: out/dataset/cornell_noisebase, format: noisebase}
