"""The BO layer: study data in, suggestion out (no HTTP, no storage, no locks)."""

from gmmbo.service.bo import thread_settings

# Before any GP is built: GPyTorch's settings must be per thread in a multi-threaded server.
thread_settings.install()
