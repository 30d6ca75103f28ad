"""Pipeline: files, streaming, caching and products over the format and math layers."""
