"""The train stage: training views, losses, phases, feature buffer, keyframe building."""
