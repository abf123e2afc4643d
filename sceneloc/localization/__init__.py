"""The localize stage: query images, the network's pose (RANSAC PnP), refinement, keyframes, output."""
