# Table 3 row "Ours": the profile's config unchanged (configs/<profile>.yaml) -- the base every
# other ablation differs from. Kept as a file so the sweep and the runner treat all rows alike.
{}
