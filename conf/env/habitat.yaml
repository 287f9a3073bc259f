# VLN-CE in Habitat (eval/envs/habitat.py, habitat-sim 0.2.4, GPU): MP3D scenes, navmesh geodesics.
# Pair with dataset=r2r or dataset=rxr; see docs/habitat_gpu.md.
name: habitat
scenes_dir: ${paths.data_dir}/scene_datasets   # holds mp3d/{scan}/{scan}.glb (+ .navmesh); relative to the repository root
preset: ${model.name} # the evaluated model's camera: streamvln 640x480, hfov 79 | navila 512x512, hfov 90
width: null           # null: the preset's
height: null
hfov: null
sensor_height: 1.25   # VLN-CE R2R / StreamVLN / NaVILA (habitat defaults); VLN-CE's RxR-CE challenge config: 0.88
agent_height: 1.5     # RxR-CE challenge config: 0.88
agent_radius: 0.1     # RxR-CE challenge config: 0.18
allow_sliding: true   # RxR-CE challenge config: false
gpu_device_id: ${oc.decode:${oc.env:LOCAL_RANK,0}}   # rendering GPU: torchrun's LOCAL_RANK, else 0
max_steps: ${oc.select:dataset.max_steps,500}               # the dataset's protocol where it sets one, else VLN-CE's
success_distance: ${oc.select:dataset.success_distance,3.0}  # m; likewise
