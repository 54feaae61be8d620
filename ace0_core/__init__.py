"""ACE0 scene coordinate reconstruction: the engine. Never imports nerfstudio."""

__version__ = "0.1.0"
