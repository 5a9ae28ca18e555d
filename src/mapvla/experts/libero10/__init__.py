"""Scripted experts for the ten libero_10 tasks, one module per scene (importing it registers the experts).

======  ==========================================  =============================
task    expert                                      module
======  ==========================================  =============================
0, 1, 7 soup / sauce / cream cheese / butter        :mod:`.basket`
        in the basket
2, 8    stove knob and moka pots                    :mod:`.stove`
3       bowl into the bottom drawer, close it       :mod:`.drawer`
4, 6    mugs on plates, pudding right of the plate  :mod:`.plates`
5       book into the caddy's back compartment      :mod:`.caddy`
9       mug into the microwave, close the door      :mod:`.microwave`
======  ==========================================  =============================
"""

from mapvla.experts.libero10 import basket, caddy, drawer, microwave, plates, stove

__all__ = ["basket", "caddy", "drawer", "microwave", "plates", "stove"]
