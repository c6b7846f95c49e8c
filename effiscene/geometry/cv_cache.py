"""OpenCV algorithm objects kept per thread, so that their buffers outlive a call.

``cv2.DISOpticalFlow`` and ``cv2.VariationalRefinement`` allocate their pyramids and work
images on the first ``calc`` of a size and keep them for the next (``cv2.StereoBM``, of
:mod:`effiscene.geometry.block_match`, its buffers likewise). Made anew on every call,
each frame pays for those allocations again: large blocks come from fresh memory pages, and
the first touch of each page is a page fault. With DIS's search down to the working size, the
pipeline took 11.3k minor page faults and 39 ms of system CPU a frame with the objects made
anew, 5.2k and 20 ms with them kept, and its time went from 80.7 to 71.1 ms (models/README.md,
"The search down to the working size"). The flows are byte-identical.

An object is not safe to share between threads, so each thread has its own: :func:`cached`
keeps up to :data:`CACHE_SIZE` per thread, the least recently used dropped first.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from typing import Any, Callable, Hashable

__all__ = ["CACHE_SIZE", "cached"]

#: Objects kept per thread: a configuration at a size each (the pipeline's flow thread uses five
#: or fewer: the search and the refinement's two levels, forward and, with ``pnp_mask="fb"``,
#: backward at the same sizes; its depth worker a block matcher at DepthCNN's size, and with
#: ``depth_refine="match+select+full"`` one at the input's size, with ``"match+select+tiles"`` one for
#: all its crops).
CACHE_SIZE = 8

_local = threading.local()


def cached(key: Hashable, make: Callable[[], Any]) -> Any:
    """This thread's object for ``key`` (the configuration and the frame size it runs at), made by
    ``make()`` the first time."""
    store = getattr(_local, "store", None)
    if store is None:
        store = _local.store = OrderedDict()
    obj = store.get(key)
    if obj is None:
        obj = store[key] = make()
        if len(store) > CACHE_SIZE:
            store.popitem(last=False)
    else:
        store.move_to_end(key)
    return obj
