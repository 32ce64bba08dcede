# Paper profile: the paper's settings of configs/base.yaml on one GPU. The data is the folder
# format; for the paper's three datasets add configs/data/paper_mixed.yaml, whose data section
# replaces this one.
base: base.yaml
run_dir: runs/paper
