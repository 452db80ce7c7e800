from ._base import AbstractPlant as AbstractPlant
from .generator import SynchronousGenerator as SynchronousGenerator
from .rlc import InverterRLC as InverterRLC
