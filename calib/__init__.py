"""Camera and ship-frame geometry: panorama crops, intrinsics, deck table, normalization."""
