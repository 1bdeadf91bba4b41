"""The HTTP API's parts, wired by :func:`lidarslam.service.app.create_app`.

One router per concern: :mod:`.health` (liveness, readiness), :mod:`.sessions` (create, status, token, delete,
the admin's list and clear), :mod:`.frames` (uploads), :mod:`.results` (poses and downloads), :mod:`.events` (the
live event stream). Shared by them: :mod:`.access` (tokens, rate limits), :mod:`.errors` (every error as JSON),
:mod:`.schemas` (request and response models), :mod:`.bodies` (a frame request's body to an upload).
"""
