"""Release a finished diagram's Python objects: what one ``simulate()`` would otherwise keep.

Each ``simulate()`` in one process kept about 1.8 MB and 385 objects that survive
``gc.collect()``: the whole diagram (its builder, the plant, every system and port). The cause
is in pydrake 1.51's bindings, not in this package: a Python subclass of ``LeafSystem`` (or
``Diagram``) that declares a port is tied to the port object by pydrake's ``ref_cycle`` (a
set of "peers" in each one's ``__dict__``), and the garbage collector never frees that cycle
(measured: a subclass with one input port and nothing else is never collected; the same port
on a plain ``LeafSystem()`` is; the subclass's traversal reports its ``__dict__`` twice). And
an output port or event whose callback is a bound method holds the system from C++, where the
collector cannot see it.

:func:`release_diagram` breaks both by hand once a run is over and nothing will use its
diagram again: it empties the peer sets of every system and port of the diagram, and the
``__dict__`` of every Python-defined system (its models, buffers and callbacks' targets), so
the C++ side is left holding empty shells. ``simulate()`` calls it on the loop it built; a
script that builds its own loop keeps it as long as it likes.
"""

from __future__ import annotations

_PEERS = "_pydrake_internal_ref_cycle_peers"


def _unpeer(obj) -> None:
    d = getattr(obj, "__dict__", None)
    if not d:
        return
    peers = d.get(_PEERS)
    if peers:
        for other in list(peers):
            other_peers = getattr(other, "__dict__", {}).get(_PEERS)
            if other_peers is not None:
                other_peers.discard(obj)
        peers.clear()


def _systems(diagram):
    out = []
    stack = [diagram]
    while stack:
        system = stack.pop()
        out.append(system)
        get = getattr(system, "GetSystems", None)
        if get is not None:
            stack.extend(get())
    return out


def release_diagram(diagram, *others) -> None:
    """Break the reference cycles of ``diagram`` (and of ``others``: a builder, a simulator)
    that the collector cannot free (see the module's docstring). The diagram must not be used
    afterwards."""
    systems = _systems(diagram)
    for system in systems:
        for i in range(system.num_input_ports()):
            _unpeer(system.get_input_port(i))
        for i in range(system.num_output_ports()):
            _unpeer(system.get_output_port(i))
        _unpeer(system)
    for obj in others:
        _unpeer(obj)
    for system in systems:
        if type(system).__module__.split(".")[0] != "pydrake":  # ours: a Python-defined system
            d = getattr(system, "__dict__", None)
            if d:
                d.clear()


def weak_callback(method):
    """A port or event callback that calls the bound ``method`` through a weak reference to
    its object: C++ then holds a plain function, not the system (so no cycle through C++ that
    the collector cannot see). The system itself is kept alive by its diagram as usual."""
    import weakref

    # weak to the system only: the function is held (a WeakMethod would also drop a function
    # that only the class held, e.g. one a profiler wrapped and has since put back)
    ref, function = weakref.ref(method.__self__), method.__func__
    name = getattr(method, "__name__", "callback")

    def call(*args):
        system = ref()
        if system is None:
            raise RuntimeError(f"{name}: its system no longer exists")
        return function(system, *args)

    call.__name__ = name
    return call


#: the LeafSystem methods whose callback arguments :func:`weak_callbacks` makes weak
_DECLARE = ("DeclareVectorOutputPort", "DeclareAbstractOutputPort", "DeclarePeriodicDiscreteUpdateEvent",
            "DeclarePeriodicPublishEvent", "DeclareForcedPublishEvent", "DeclareInitializationDiscreteUpdateEvent",
            "DeclarePerStepPublishEvent")


def _weaken(system, value):
    import functools
    import inspect

    if inspect.ismethod(value) and value.__self__ is system:
        return weak_callback(value)
    if isinstance(value, functools.partial) and inspect.ismethod(value.func) and value.func.__self__ is system:
        return functools.partial(weak_callback(value.func), *value.args, **value.keywords)
    return value


def weak_callbacks(cls):
    """Class decorator for a LeafSystem subclass: every bound method of the instance given as
    a callback to the Declare* methods of :data:`_DECLARE` (positionally or by keyword, also
    inside a ``functools.partial``) is passed as :func:`weak_callback`, so no C++ port or event
    holds the system (see the module's docstring). Behaviour is otherwise unchanged."""
    for name in _DECLARE:
        base = getattr(cls, name, None)
        if base is None:
            continue

        def declare(self, *args, _base=base, **kwargs):
            args = tuple(_weaken(self, a) for a in args)
            kwargs = {k: _weaken(self, v) for k, v in kwargs.items()}
            return _base(self, *args, **kwargs)

        declare.__name__ = name
        setattr(cls, name, declare)
    return cls
