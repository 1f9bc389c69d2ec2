import os
import sys

# The package under test is deploy/models/la3d_models.
sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
