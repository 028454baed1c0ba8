"""The live system: chord events in (OSC, MIDI), hand poses out (VMC, WebSocket), the viewer.

* ``schedule``  the retargetable Hermite motion (pure, clock-free)
* ``vmc``       bone quaternions in VMC's convention, OSC bundles
* ``midi``      held notes -> chord, virtual and in-memory ports
* ``web``       the viewer's static files and the WebSocket feed (``static/``: page, three.js)
* ``bridge``    threads, clock, sockets, latency and jitter stats (``docs/live.md``)
"""
from vpcalib.core._lazy import attach as _attach

_EXPORTS = {
    "Bridge": "bridge",
    "BridgeConfig": "bridge",
    "format_stats": "bridge",
    "ChordRecognizer": "midi",
    "LoopbackPort": "midi",
    "load_midi_map": "midi",
    "table_chord_sets": "midi",
    "LiveMotion": "schedule",
    "LiveState": "schedule",
    "Segment": "schedule",
    "UnknownChord": "schedule",
    "bone_quaternions": "vmc",
    "build_bundle": "vmc",
    "parse_bundle": "vmc",
    "WebServer": "web",
}
__getattr__, __dir__, __all__ = _attach(__name__, _EXPORTS)
