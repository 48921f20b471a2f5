"""Generic (raxel) intrinsics: one ray per pixel from monitor registrations."""
