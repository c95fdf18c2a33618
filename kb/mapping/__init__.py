"""3D maps and 2D grids: OctoMap decoding and encoding, slices and projections, map_server files."""
