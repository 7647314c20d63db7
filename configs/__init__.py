"""ml_collections config files (`get_config()`); DEFAULT is the tiny synthetic one, found from any working directory."""

import os

DEFAULT = os.path.join(os.path.dirname(os.path.abspath(__file__)), 'synthetic_tiny.py')
