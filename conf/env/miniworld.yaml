# Embedded MiniWorld houses (eval/envs/miniworld/): CPU rendering through EGL, walls, geodesic distances.
name: miniworld
max_steps: ${oc.select:dataset.max_steps,500}               # the dataset's protocol where it sets one, else VLN-CE's
image_size: null   # frame side (px); null: the model's input size (zoo agent 168, SigLIP-so400m 384)
success_distance: ${oc.select:dataset.success_distance,3.0}  # m; likewise
signs: true        # room-name signs on the walls
camera_height: 1.25  # m (StreamVLN's Habitat camera; MiniWorld's own 1.5)
hfov: 79            # degrees (StreamVLN's; square frames: also the vertical field of view; MiniWorld's 60)
