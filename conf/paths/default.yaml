# Where data and outputs live, relative to the project root (or absolute).
data_dir: data            # VLN-CE episodes in data_dir/datasets, Matterport3D scenes in data_dir/scene_datasets
output_dir: outputs       # run folders (out_dir)
