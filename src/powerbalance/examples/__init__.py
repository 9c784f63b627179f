"""The paper's examples as library modules: §5.1 (:mod:`.ph_lti`) and §5.2 (:mod:`.circuit`)."""

from . import circuit, ph_lti

EXAMPLES = {"circuit": circuit, "ph": ph_lti}

__all__ = ["circuit", "ph_lti", "EXAMPLES"]
