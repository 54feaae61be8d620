"""nerfstudio adapter for the ACE0 engine (`ace0_core`)."""
