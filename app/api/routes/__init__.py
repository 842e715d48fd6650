"""The service's routes, by resource: ``/v1`` predictions, the Open Inference Protocol
(``/v2``), and operations (metrics, admin)."""
