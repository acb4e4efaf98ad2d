"""vrkit: viewpoint robustness for bird's-eye-view segmentation."""
