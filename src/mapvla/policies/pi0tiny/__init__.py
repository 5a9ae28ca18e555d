"""The built-in pi0-style policy: configuration, modeling, processing (LeRobot's one-folder-per-policy layout)."""

from mapvla.policies.pi0tiny.configuration import Pi0TinyConfig
from mapvla.policies.pi0tiny.modeling import Pi0TinyPolicy

__all__ = ["Pi0TinyConfig", "Pi0TinyPolicy"]
