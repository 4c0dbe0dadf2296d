"""Constants and helpers shared by the test modules (``from helpers import ...``; conftest.py holds fixtures only).

pytest puts this folder on ``sys.path`` (``rootdir/tests`` has no ``__init__.py``, and the default ``prepend``
import mode inserts it), so the test modules import this file by its name.
"""

#: Small images keep CNN tests fast; 40 px is the smallest size SB3's NatureCNN accepts with margin.
SMALL_IMAGE = 40
#: A NatureCNN with a 16-d output and one 16-unit hidden layer: the smallest CnnPolicy of the tests.
TINY_CNN = {"features_extractor_kwargs": {"features_dim": 16}, "net_arch": [16]}
