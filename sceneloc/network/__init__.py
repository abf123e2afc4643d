"""The scene coordinate network: encoder, head, model file, int8 queries, prediction, keyframe data."""
