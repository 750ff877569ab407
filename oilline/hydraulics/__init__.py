"""Pure hydraulic numerics of the pipeline: no I/O, no asyncio."""
