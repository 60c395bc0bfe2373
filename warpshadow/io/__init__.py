"""Output files: EXR images of named float channels and dependency-free PNG previews (`io.exr`)."""
