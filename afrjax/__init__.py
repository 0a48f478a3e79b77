"""afrjax: individual-cylinder A/F estimation from one wide-band lambda sensor, in JAX."""
__version__ = "0.1.0"
