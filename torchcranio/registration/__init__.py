"""registration."""

# Dense correspondence (thesis §4.3, §5.2, Appendix B). Binding ``register`` and ``sacpd`` here
# makes ``torchcranio.registration.register(...)`` the function; the modules stay importable by
# their full paths.
from torchcranio.registration.adaptive_template import adaptive_template
from torchcranio.registration.icpd import icpd
from torchcranio.registration.lb_projection import laplacian_editing, lb_projection
from torchcranio.registration.options import CPDLB, ICPD, SACPDLB, MethodOptions
from torchcranio.registration.placement import place
from torchcranio.registration.register import RegistrationBatch, RegistrationResult, register
from torchcranio.registration.sacpd import sacpd

__all__ = [
    *globals().get("__all__", []),
    "CPDLB",
    "ICPD",
    "MethodOptions",
    "SACPDLB",
    "adaptive_template",
    "icpd",
    "laplacian_editing",
    "lb_projection",
    "place",
    "register",
    "RegistrationResult",
    "RegistrationBatch",
    "sacpd",
]
