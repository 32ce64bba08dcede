"""Registration baselines of the paper (Sec. 3): NiftyReg (iterative, :mod:`.niftyreg`), and the
learning-based VoxelMorph (:mod:`.voxelmorph`) and WeaklySup (:mod:`.weaklysup`) on dense
displacement fields (:mod:`.dense`, :mod:`.losses`, :mod:`.module`), behind the evaluation's
interface (:mod:`.methods`). Submodules are imported on use (the networks need MONAI)."""
