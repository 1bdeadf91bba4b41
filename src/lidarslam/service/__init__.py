"""The mapping service: an HTTP API storing frames in a database, a worker building maps, a web viewer.

Import :func:`lidarslam.service.app.create_app` for the ASGI app and :class:`lidarslam.service.worker.Worker`
for the processing loop; both take a :class:`lidarslam.service.settings.Settings`.
"""
