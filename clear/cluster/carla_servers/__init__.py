"""CARLA server supervision on a simulator node: N servers per GPU on distinct ports, kept alive.

Modules: ``config`` (settings, each server's ports and argv), ``processes`` (ports and process groups of
this host), ``supervisor`` (``CarlaServerSupervisor``), ``cli`` (the command line, ``__main__``).

Why: at the paper's scale every V100 runs two CARLA servers, and the simulator actor on that GPU drives
its envs through them. A CARLA server crashes (Unreal segfaults, GPU resets, OOM kills) or stops
answering; the simulator pool then loses the episodes in flight (``clear.rollout.sim_recovery``) and
needs a fresh server on the same port to reset onto. ``CarlaServerSupervisor`` is that node-local
guarantee: it starts ``servers_per_gpu`` servers on every GPU listed, each on its own port block,
health-checks them, restarts a dead or unresponsive one with capped exponential back-off, and gives up
(so that systemd or whoever runs it notices) once one restarts too often. ``python -m
clear.cluster.carla_servers`` runs it in the foreground until SIGTERM (``infra/carla/``: a systemd
unit, and the autossh tunnel for CARLA hosts outside the Ray cluster).

Port layout. Server ``i`` (GPU-major: the servers of ``gpus[0]`` first) gets the rpc port
``base_port + i * port_stride``. A CARLA server binds three TCP ports: the rpc port N, the streaming
port N+1 and the secondary (multi-GPU) port N+2. Sources: the CARLA docs, "Quickstart extras" /
command-line options (carla.readthedocs.io/en/latest/ext_quickstart/: "-carla-rpc-port=N - Listen for
client connections at port N. Streaming port is set to N+1 by default."), the multi-GPU page
(carla.readthedocs.io/en/0.9.15/adv_multigpu/: the primary listens for secondaries on 2002 by default),
and ``UCarlaSettings::LoadSettings`` in CARLA's ``Carla/Settings/CarlaSettings.cpp``
(``RPCPort = Value; StreamingPort = Value + 1u; SecondaryPort = Value + 2u;``). So ``port_stride`` must
be at least 3. The supervisor passes all three ports explicitly (``ServerSpec``'s port properties), so
the layout does not depend on a CARLA version's defaults, and it never uses ``-carla-streaming-port=0``
(a random port): the tunnel in ``infra/carla/`` must know the streaming port in advance.

Traffic Manager port. CARLA's Traffic Manager is not part of the server: it runs in the client process
and binds its own port on the *client's* host (CARLA's default 8000), so two clients on one host need two
TM ports. With the default ``port_stride`` 4, rpc+3 is bound by no server and forwarded by no tunnel:
it is the natural TM port of the client driving that server (``CarlaConnectionConfig.traffic_manager_port``
carries it; nothing uses it yet).

GPU selection. Each server runs with ``CUDA_VISIBLE_DEVICES=<gpu>`` and ``gpu_args`` (default
``-graphicsadapter=<gpu>``, the Unreal flag CARLA users pass to pick the Vulkan adapter; the multi-GPU
docs use the equivalent ``-ini:[/Script/Engine.RendererSettings]:r.GraphicsAdapter=<gpu>``). Vulkan
numbers adapters in its own order, which need not match ``nvidia-smi``'s: check with ``nvidia-smi``
that each server landed on its GPU (``infra/carla/README.md``). Not verified here (no GPU, no CARLA).

Health. A server is healthy when a TCP connect to its rpc port succeeds within ``health_timeout_s``
(``clear.sim_link.server_alive``: a plain socket, no ``carla`` import). A new server has
``startup_timeout_s`` to start answering (CARLA takes tens of seconds to load a map); after it answered
once, ``unhealthy_checks`` failed checks in a row count as a hang. What this cannot see: a process that
is frozen while its listening socket stays open still passes (the kernel completes the TCP handshake);
the simulator pool's ``step_timeout_s`` catches that case on the client side.

Restarts. A server that exited, or failed its health checks (then it is stopped first), is started again
after ``backoff_delay(attempt, backoff_base_s, backoff_cap_s)`` = ``backoff_base_s * 2**(attempt-1)``
capped at ``backoff_cap_s`` (the CARLA client's back-off function, ``clear.envs.carla.connection``),
where ``attempt`` counts the failures since the server last stayed healthy for ``healthy_reset_s``.
Every failure is logged with the server's index, rpc port, GPU, exit code and attempt number. More than
``max_restarts`` restarts within ``restart_window_s`` and the supervisor gives up on that server:
``gave_up()`` turns true and the command line exits with status 1 after stopping the rest, so a systemd
``Restart=on-failure`` starts everything afresh after its own delay.

Processes. Each server starts in its own session and process group (``CarlaUE4.sh`` runs the
``CarlaUE4-Linux-Shipping`` binary as a child; signalling the shell alone would orphan it). Stopping a
server signals its whole group: SIGTERM, then SIGKILL after ``stop_grace_s``, then waits up to
``REAP_AFTER_KILL_S`` for every member of the group to be gone. A server whose leader
exited has the rest of its group stopped the same way before it is started again. The monitor checks
the servers one after another, so a stop that takes the whole grace delays the others' checks as long.
"""
