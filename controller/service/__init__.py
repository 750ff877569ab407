"""The controller service: asyncio shell around the control core (I/O, cycle, historian, dispatch)."""
