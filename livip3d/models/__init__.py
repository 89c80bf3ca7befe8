"""Li-ViP3D++ modules written on livip3d.ops."""
