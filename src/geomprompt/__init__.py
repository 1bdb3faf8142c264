"""GeomPrompt: task-driven geometric prompts for frozen RGB-D segmenters.

Importing the package has no side effects (no CUDA, network or global state).
"""

__version__ = "0.1.0"
