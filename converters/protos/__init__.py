"""Waymo Open Dataset protobuf definitions (the public subset a reader needs) and their generated code."""
