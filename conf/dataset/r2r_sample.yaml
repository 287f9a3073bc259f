# The first 30 real R2R-CE val_unseen episodes (VLN-CE release), shipped in eval/data.
name: r2r_sample
loader: vlnce_file   # eval.datasets registry
path: eval/data/r2r_vlnce_v1-3_preprocessed_val_unseen_sample.json
gt_path: eval/data/r2r_vlnce_v1-3_preprocessed_val_unseen_gt_sample.json
languages: null
