# Denoised equal time: equal_time.yaml's four shared scenes and methods (pt 1-64 spp, restir_pt, restcv) with every
# measured frame denoised by OIDN and by a TinyDenoiser trained per scene on a held-out split (two other camera
# poses, +-6 degrees of yaw, and other seeds; never the evaluated view, seed or frames). 64 px (longer side): the
# training renders and the references of the training poses cost about as much again as the bench itself.
#   torch-restcv bench configs/bench/denoised.yaml --set 'entries.*.render.threads=1'
description: "Denoised equal time (OIDN, torch CNN) on cornell-box, veach-ajar, veach-mis, bathroom (64 px): pt 1-64 spp vs restir_pt, restcv."
seed: 0
torch_threads: 1
defaults: {resolution: 64, max_depth: 8, frames: 4, warmup: 4}
reference: {spp: 1024}
mitsuba: {enabled: false}
denoise: {oidn: true, torch: true, poses: 2, pose_degrees: 6, train_frames: 2, reference_spp: 256, epochs: 60}
entries:
  - {scene: ../../../shared/scenes/cornell-box/scene.xml, label: cornell-box, methods: &methods [
      {method: pt, spp: [1, 2, 4, 8, 16, 32, 64]}, {method: restir_pt}, {method: restcv}]}
  - {scene: ../../../shared/scenes/veach-ajar/scene.xml, label: veach-ajar, methods: *methods}
  - {scene: ../../../shared/scenes/veach-mis/scene_tess.xml, label: veach-mis, methods: *methods}
  - {scene: ../../../shared/scenes/bathroom/scene.xml, label: bathroom, methods: *methods}
# --quick: 32 px, 2 frames, OIDN only (quick.denoise_torch is false).
quick: {resolution: 32, frames: 2, warmup: 2, reference_spp: 256, max_spp: 64, mitsuba_repeats: 1}
