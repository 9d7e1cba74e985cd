#!/usr/bin/env bash
# SSH tunnel (autossh) from this host to the CARLA servers of one host outside the Ray cluster.
#
#   carla-tunnel.sh [--dry-run] DESTINATION
#
# DESTINATION is an ssh destination, best a Host alias in ~/.ssh/config of the user running this (with
# HostName, User, IdentityFile and a pinned host key: see infra/carla/README.md). For every CARLA server
# on that host it forwards 127.0.0.1:P on this host to 127.0.0.1:P on the CARLA host, for P = its rpc
# port and P = its streaming port (rpc+1). The local end binds loopback only, so nothing on this host's
# network interfaces is opened; the remote end reaches CARLA over its loopback, so the CARLA host's
# firewall can close the CARLA ports to the network entirely. Local and remote port numbers are equal on
# purpose: the sensor stream token a CARLA server hands out carries its streaming port, which the client
# then dials on the rpc host (127.0.0.1 here).
#
# The layout must match the supervisor's (clear/cluster/carla_servers/) on the CARLA host:
#   CARLA_BASE_PORT    rpc port of server 0           (default 2000; supervisor: base_port)
#   CARLA_SERVERS      number of servers on the host  (default 2;    supervisor: len(gpus) x servers_per_gpu)
#   CARLA_PORT_STRIDE  distance between rpc ports     (default 4;    supervisor: port_stride)
#
# --dry-run prints the autossh command instead of running it (tests/test_carla_servers.py checks it).
set -euo pipefail

dry_run=0
if [[ "${1:-}" == "--dry-run" ]]; then
    dry_run=1
    shift
fi
if [[ $# -ne 1 || -z "$1" || "$1" == -* ]]; then
    echo "usage: $0 [--dry-run] DESTINATION" >&2
    exit 2
fi
destination=$1

base_port=${CARLA_BASE_PORT:-2000}
servers=${CARLA_SERVERS:-2}
stride=${CARLA_PORT_STRIDE:-4}
for name in base_port servers stride; do
    if ! [[ "${!name}" =~ ^[0-9]+$ ]]; then
        echo "$0: ${name} must be a whole number, got '${!name}'" >&2
        exit 2
    fi
done
if (( stride < 3 )); then
    # A CARLA server binds rpc, rpc+1 (streaming) and rpc+2 (secondary): closer servers collide.
    echo "$0: CARLA_PORT_STRIDE must be >= 3, got ${stride}" >&2
    exit 2
fi
if (( servers < 1 || base_port < 1024 || base_port + (servers - 1) * stride + 1 > 65535 )); then
    echo "$0: CARLA_BASE_PORT=${base_port} CARLA_SERVERS=${servers} CARLA_PORT_STRIDE=${stride} is not a valid layout" >&2
    exit 2
fi

forwards=()
for (( i = 0; i < servers; i++ )); do
    rpc=$(( base_port + i * stride ))
    for port in "${rpc}" "$(( rpc + 1 ))"; do
        forwards+=(-L "127.0.0.1:${port}:127.0.0.1:${port}")
    done
done

command=(
    autossh -M 0 -N
    -o ServerAliveInterval=10 -o ServerAliveCountMax=3 -o ExitOnForwardFailure=yes
    -o BatchMode=yes -o PasswordAuthentication=no -o KbdInteractiveAuthentication=no
    -o StrictHostKeyChecking=yes -o GatewayPorts=no
    "${forwards[@]}"
    "${destination}"
)

if (( dry_run )); then
    printf '%q ' "${command[@]}"
    printf '\n'
    exit 0
fi
# autossh restarts ssh when it dies (-M 0: no monitor port; ServerAlive* detect a dead link within ~30 s).
# AUTOSSH_GATETIME=0: keep retrying even when the very first connection fails (e.g. at boot).
export AUTOSSH_GATETIME=0
exec "${command[@]}"
