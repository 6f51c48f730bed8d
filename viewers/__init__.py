"""pyvista apps over a geo_relight scene bundle (``geo-relight view``, ``compare-normals``, ``report``).

Each app is a function that builds and returns its plotter (never blocking),
and shows it only on the interactive path:

* :mod:`viewers.state`: the viewer's state, an edits list with an undo stack,
  and the callbacks that turn widget values into edit dicts. Plain Python,
  testable without rendering.
* :mod:`viewers.frames`: what the panes show, computed with the 2-D
  pipeline's own :class:`geo_relight.relight.Relighter` (the relit image, the
  colours of the cloud's points, the environment cross with the caps drawn).
  No VTK.
* :mod:`viewers.relight_view`: the relighting viewer (3-D cloud or depth mesh
  beside the relit image, the environment, widgets, picking, keys).
* :mod:`viewers.compare`: raw vs refined normals side by side, and their
  angular difference.
* :mod:`viewers.report`: a labelled contact sheet of one bundle (no VTK).

``import viewers`` is light: pyvista is imported by the functions that render.
"""

__all__ = ["state", "frames", "relight_view", "compare", "report"]
