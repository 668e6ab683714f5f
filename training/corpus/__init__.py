"""The embedded motion-language corpus: action specifications, motion synthesis, captions, writing."""
