"""The grasp math: rectangles and grasps, transforms, belief maps, the rectangle metric, GMM ranking
and its compiled kernels. Pure numpy (torch only where ranking takes tensors); no file access."""
