"""dvf: Distributed Value Functions (Schneider et al., ICML 1999) over Eclipse Zenoh."""

__version__ = "0.3.0"
