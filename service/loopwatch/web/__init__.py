"""``loopwatch web``: the operator's view in a browser and the Prometheus metrics.

:class:`~loopwatch.web.plant_view.PlantView` subscribes to loopwatch's keys over Zenoh and keeps
what the pages show; :func:`~loopwatch.web.app.create_app` is the Starlette (ASGI) app that
serves them; :mod:`~loopwatch.web.metrics` is the ``/metrics`` exposition. The pages and the
chart script are files of this package (``static/``): a plant network has no internet.
"""
