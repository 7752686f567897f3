#!/usr/bin/env bash
# Bring the rig's CAN interface up with its bit rate and transmit queue length.
#
#   sudo deploy/can-up.sh RIG.toml              from the rig file's [bus] (via tdcr doctor)
#   sudo deploy/can-up.sh --channel can0 --bitrate 1000000 --txqueuelen 24
#   deploy/can-up.sh --dry-run RIG.toml         print the ip commands, change nothing
#
# The values come from `python -m tdcr.doctor --print-can-setup --rig RIG.toml`
# (CHANNEL, KIND can|vcan, BITRATE, TXQUEUELEN); the project's .venv python is used unless
# TDCR_PYTHON names another. A vcan interface is created when missing and gets no bit rate.
set -euo pipefail

here=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
python=${TDCR_PYTHON:-$here/.venv/bin/python}
[ -x "$python" ] || python=python3

dry=0
rig=""
channel="" kind="" bitrate="" txqueuelen=""
usage() { sed -n '2,10p' "$0" | sed 's/^# \{0,1\}//' >&2; exit 2; }
while [ $# -gt 0 ]; do
    case "$1" in
        --dry-run) dry=1 ;;
        --channel) channel=${2:?--channel needs a value}; shift ;;
        --bitrate) bitrate=${2:?--bitrate needs a value}; shift ;;
        --txqueuelen) txqueuelen=${2:?--txqueuelen needs a value}; shift ;;
        -h|--help) usage ;;
        -*) echo "can-up.sh: unknown option $1" >&2; usage ;;
        *) rig=$1 ;;
    esac
    shift
done

if [ -n "$rig" ]; then
    setup=$(PYTHONPATH="$here${PYTHONPATH:+:$PYTHONPATH}" \
            "$python" -m tdcr.doctor --print-can-setup --rig "$rig")
    for word in $setup; do
        case "$word" in
            CHANNEL=*) channel=${word#CHANNEL=} ;;
            KIND=*) kind=${word#KIND=} ;;
            BITRATE=*) bitrate=${word#BITRATE=} ;;
            TXQUEUELEN=*) txqueuelen=${word#TXQUEUELEN=} ;;
        esac
    done
fi
if [ -z "$channel" ] || [ -z "$bitrate" ] || [ -z "$txqueuelen" ]; then
    echo "can-up.sh: give a rig file, or --channel, --bitrate and --txqueuelen" >&2
    usage
fi
case "$bitrate$txqueuelen" in *[!0-9]*) echo "can-up.sh: bitrate and txqueuelen must be whole numbers" >&2; exit 2 ;; esac
[ -n "$kind" ] || case "$channel" in vcan*) kind=vcan ;; *) kind=can ;; esac

run() {
    echo "+ $*"
    [ "$dry" = 1 ] || "$@"
}

if [ "$kind" = vcan ]; then
    if [ ! -e "/sys/class/net/$channel" ]; then
        run ip link add dev "$channel" type vcan
    fi
    run ip link set "$channel" txqueuelen "$txqueuelen"
    run ip link set "$channel" up
else
    if [ ! -e "/sys/class/net/$channel" ] && [ "$dry" = 0 ]; then
        echo "can-up.sh: no interface $channel: plug in the USB-CAN adapter (ip link lists it)" >&2
        exit 1
    fi
    run ip link set "$channel" down
    run ip link set "$channel" type can bitrate "$bitrate"
    run ip link set "$channel" txqueuelen "$txqueuelen"
    run ip link set "$channel" up
fi
[ "$dry" = 1 ] || ip -details link show "$channel"
