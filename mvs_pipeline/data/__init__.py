"""Training data: procedural synthetic scenes, MVSNet-layout datasets (synthetic, DTU, BlendedMVS) and augmentation."""
