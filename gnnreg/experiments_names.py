"""Row labels of the baseline variants, as the paper's appendix tables print them."""

BASELINE_LABELS = {
    "weaklysup_bce": "WeaklySup-BCE",
    "weaklysup_dice": "WeaklySup-Dice",
    "weaklysup_bce_ssd": "WeaklySup-BCE-SSD",
    "voxelmorph_bce_ssd": "VoxelMorph-BCE-SSD",
    "voxelmorph_dice": "VoxelMorph-Dice",
    "voxelmorph_dice_ssd": "VoxelMorph-Dice-SSD",
    "voxelmorph_dice_ncc": "VoxelMorph-Dice-NCC",
}


def baseline_label(name: str) -> str:
    return BASELINE_LABELS.get(name, name)
