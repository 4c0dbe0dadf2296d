"""The layout of a filter bundle (:mod:`sb3_hjsafe.shield.bundle`): what its manifest says it is, the versions
read and written, and the names of its files."""

#: what a bundle's manifest says it is
BUNDLE_FORMAT = "sb3_hjsafe.filter_bundle"
#: the manifest version this module writes
FORMAT_VERSION = 1
#: the manifest versions this module reads
READABLE_VERSIONS = (1,)
MANIFEST_FILE = "sb3_hjsafe_filter.json"
CONFIG_FILE = "config.json"
RESULTS_FILE = "results.json"
CARD_FILE = "README.md"
WORLD_MODEL_DIR = "world_model"
CLASSIFIER_FILE = "failure_classifier.safetensors"
