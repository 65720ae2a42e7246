"""Building blocks shared by the algorithms: buffers, datasets, augmentation, regularizers."""
