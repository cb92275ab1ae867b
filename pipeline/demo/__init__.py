"""The embedded demo world: a procedural multi-sensor LiDAR world written in every native layout."""
