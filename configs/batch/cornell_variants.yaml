# Built-in Cornell variants x seeds, inheriting the README job (configs/cornell_box.yaml).
base: ../cornell_box.yaml
render: {width: 64, height: 64, spp: 8}
output: {dir: out/batch_cornell}
matrix:
  scene: [builtin:cornell_box:diffuse, builtin:cornell_box:glossy, builtin:cornell_box:plastic]
  render.seed: [0, 1]
batch:
  template: "{scene}/seed{seed}/{frame:04d}"
