"""The way out of Python training: a trained policy exported to a standard format (export.py, `tprl export`)
and the whole stack (policy -> hybrid A* -> MPC -> emergency brake) as a decision server that another simulator
or a car's computer talks to over TCP (server.py, protocol.py, `tprl serve`). See docs/bridge.md.
"""

from tprl_sumo.lazy import lazy_exports

__all__ = ["export_policy", "ExportedPolicy", "ExportResult", "training_scaling", "FORMATS",
           "DecisionServer", "ServerConfig", "ServerThread", "Session", "ServeClient", "FrameError",
           "ProtocolError", "PROTOCOL_VERSION"]

__getattr__ = lazy_exports(__name__, {
    "export_policy": "export", "ExportedPolicy": "export", "ExportResult": "export",
    "training_scaling": "export", "FORMATS": "export",
    "DecisionServer": "server", "ServerConfig": "server", "ServerThread": "server", "Session": "server",
    "ServeClient": "client", "ProtocolError": "protocol", "PROTOCOL_VERSION": "protocol",
    "FrameError": "server",
})
