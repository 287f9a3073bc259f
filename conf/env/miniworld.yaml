# Embedded MiniWorld houses (eval/envs/miniworld.py): CPU rendering through EGL, walls, geodesic distances.
name: miniworld
max_steps: 500
image_size: 224
success_distance: 3.0
signs: true        # room-name signs on the walls
