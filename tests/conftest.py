import os
import sys

# The oracles next to the tests are plain modules.
sys.path.insert(0, os.path.dirname(__file__))
