# R2R-CE (VLN-CE): data_root/R2R_VLNCE_v1-3_preprocessed/{split}/{split}.json.gz and _gt.json.gz
name: r2r
data_root: ${paths.data_dir}/datasets
split: val_unseen
