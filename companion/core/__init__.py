"""The pure core: detection, geometry, height, measurement, prediction, control, mission, supervisor, pipeline.

No sockets, files, clocks, asyncio or yaml here: time comes in as an argument (DESIGN.md)."""
