"""The ``gmmbo`` command and the programs built on the SDK.

``gmmbo.commands.cli`` is the dispatcher (``gmmbo COMMAND``); the other modules are its
subcommands and what they share: ``optimize`` (search the arm task through the service),
``demo``, ``study_commands`` (``gmmbo studies``), ``wait``, ``figures`` (the pictures of a
search), ``local_service`` (a ``gmmbo serve`` child process on loopback) and ``signals``
(SIGTERM as Ctrl-C); ``keys`` (``gmmbo keys``) works on the service's database.

This is the one place where the client side reaches the simulator (the arm task of
``gmmbo optimize``) or the service (``gmmbo keys`` opens its storage), and only when such a
command runs: ``gmmbo.client``, the SDK, imports nothing of ``gmmbo.simulator`` or
``gmmbo.service``.
"""
