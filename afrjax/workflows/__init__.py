"""The layer above the library: the config is read here and turned into typed settings.

Library functions (:mod:`afrjax.plant`, :mod:`afrjax.observer`, :mod:`afrjax.control`, ...)
take typed settings and arrays; the functions here take the validated config and call them.
:mod:`.models` reads the plant, observer and closed-loop settings.
"""
