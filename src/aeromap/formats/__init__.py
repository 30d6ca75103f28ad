"""Wire formats: pure parse and serialize, no I/O and no math.

Each module takes bytes (or a numpy uint8 view of a memory-mapped file) and
returns struct-of-arrays tables plus :class:`~aeromap.formats.skips.SkipCounts`;
serializers turn the same tables back into bytes.
"""
