# RxR-CE (VLN-CE): data_root/RxR_VLNCE_v0/{split}/{split}_{role}.json.gz and _gt.json.gz
name: rxr
data_root: ${paths.data_dir}/datasets
split: val_unseen
role: guide
languages: [en-US, en-IN]
