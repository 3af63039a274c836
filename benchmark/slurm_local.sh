#!/usr/bin/env bash
# A one-node SLURM cluster on this machine (Debian's slurm-wlm and munge, run as root), for trying
# `benchmark/studies.py --slurm` and for tests_slurm/:
#
#   benchmark/slurm_local.sh up       # install the packages if missing, write slurm.conf, start munged, slurmctld
#                                     # and slurmd, wait until sinfo shows the node idle
#   benchmark/slurm_local.sh down     # cancel what is still queued, stop the three daemons
#   benchmark/slurm_local.sh status
#
# Both are idempotent. The node has this machine's CPUs and a little under its memory; the partition is `local`
# (SLURM_LOCAL_PARTITION changes it). No cgroups (proctrack/linuxproc, task/none) and no accounting database:
# sacct does not answer here, squeue does (studies.py reads job states from squeue). A requeued job waits
# AuthInfo=cred_expire + 1 s before it may start again: 10 s here instead of SLURM's default 120 s, so that the
# tests' requeues take seconds; a lab's cluster keeps its own setting.
set -euo pipefail

CONF=/etc/slurm/slurm.conf
MARK="# written by benchmark/slurm_local.sh"
PARTITION="${SLURM_LOCAL_PARTITION:-local}"
LOGS=/var/log/slurm
CTLD_PID=/run/slurmctld.pid
SLURMD_PID=/run/slurmd.pid
MUNGE_PID=/run/munge/munged.pid

say() { echo "slurm_local: $*"; }
die() { echo "slurm_local: $*" >&2; exit 1; }
alive() { [[ -s "$1" ]] && kill -0 "$(cat "$1")" 2>/dev/null; }

install_packages() {
    if command -v slurmctld >/dev/null && command -v slurmd >/dev/null && command -v munged >/dev/null; then
        return
    fi
    say "installing slurm-wlm and munge"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq slurm-wlm munge >/dev/null
}

config() {
    local host cpus mem_mb
    host="$(hostname -s)"
    cpus="$(nproc)"
    mem_mb=$(($(awk '/^MemTotal:/ {print $2}' /proc/meminfo) / 1024 * 95 / 100))
    cat <<EOF
$MARK; it rewrites this file when this machine's CPUs or memory change
ClusterName=local
SlurmctldHost=$host
SlurmUser=root
AuthType=auth/munge
AuthInfo=cred_expire=10
StateSaveLocation=/var/spool/slurmctld
SlurmdSpoolDir=/var/spool/slurmd
SlurmctldPidFile=$CTLD_PID
SlurmdPidFile=$SLURMD_PID
SlurmctldLogFile=$LOGS/slurmctld.log
SlurmdLogFile=$LOGS/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
MpiDefault=none
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU
SchedulerType=sched/backfill
SchedulerParameters=sched_interval=5,bf_interval=5
AccountingStorageType=accounting_storage/none
JobAcctGatherType=jobacct_gather/none
JobCompType=jobcomp/filetxt
JobCompLoc=$LOGS/jobcomp.log
ReturnToService=2
SlurmdTimeout=60
KillWait=30
NodeName=$host CPUs=$cpus RealMemory=$mem_mb State=UNKNOWN
PartitionName=$PARTITION Nodes=$host Default=YES MaxTime=INFINITE State=UP
EOF
}

write_config() {
    local want
    want="$(config)"
    if [[ -e "$CONF" ]] && ! grep -q "^$MARK" "$CONF"; then
        die "$CONF exists and was not written by this script: move it away first (this script configures a one-node test cluster)."
    fi
    if [[ -e "$CONF" ]] && [[ "$(cat "$CONF")" == "$want" ]]; then
        return 1  # unchanged
    fi
    mkdir -p /etc/slurm
    echo "$want" >"$CONF"
    say "wrote $CONF"
}

start_munge() {
    if alive "$MUNGE_PID"; then return; fi
    [[ -s /etc/munge/munge.key ]] || mungekey -c -k /etc/munge/munge.key
    chown munge:munge /etc/munge/munge.key && chmod 400 /etc/munge/munge.key
    install -d -o munge -g munge -m 0755 /run/munge
    install -d -o munge -g munge -m 0700 /var/lib/munge /var/log/munge
    runuser -u munge -- /usr/sbin/munged
    for _ in $(seq 50); do munge -n </dev/null | unmunge >/dev/null 2>&1 && return; sleep 0.2; done
    die "munged did not answer (see /var/log/munge/munged.log)"
}

wait_idle() {
    local state=""
    for _ in $(seq 60); do
        state="$(sinfo -h -p "$PARTITION" -o %T 2>/dev/null | head -1)" || true
        case "$state" in
        idle | mixed | allocated) say "node $(hostname -s) $state, partition $PARTITION ($(sinfo -V))"; return ;;
        drain* | down*) scontrol update nodename="$(hostname -s)" state=resume 2>/dev/null || true ;;
        esac
        sleep 1
    done
    die "the node is not idle after 60 s (sinfo says '${state:-nothing}'; see $LOGS/slurmctld.log and $LOGS/slurmd.log)"
}

up() {
    [[ $EUID -eq 0 ]] || die "run it as root (it installs packages and starts daemons)"
    install_packages
    if write_config && { alive "$CTLD_PID" || alive "$SLURMD_PID"; }; then
        say "the configuration changed: restarting"
        down
    fi
    install -d -m 0755 /var/spool/slurmctld /var/spool/slurmd "$LOGS"
    start_munge
    alive "$CTLD_PID" || /usr/sbin/slurmctld
    alive "$SLURMD_PID" || /usr/sbin/slurmd
    wait_idle
}

stop() {  # pid file, name
    alive "$1" || return 0
    local pid
    pid="$(cat "$1")"
    kill "$pid"
    for _ in $(seq 100); do kill -0 "$pid" 2>/dev/null || return 0; sleep 0.1; done
    die "$2 (pid $pid) did not stop"
}

down() {
    if alive "$CTLD_PID" && [[ -n "$(squeue -h -o %i 2>/dev/null)" ]]; then
        say "cancelling the queued jobs: $(squeue -h -o %i | tr '\n' ' ')"
        squeue -h -o %F | sort -u | xargs -r scancel || true
        for _ in $(seq 60); do [[ -z "$(squeue -h -o %i 2>/dev/null)" ]] && break; sleep 1; done
    fi
    stop "$SLURMD_PID" slurmd
    stop "$CTLD_PID" slurmctld
    stop "$MUNGE_PID" munged
    say "stopped"
}

status() {
    for d in "$MUNGE_PID munged" "$CTLD_PID slurmctld" "$SLURMD_PID slurmd"; do
        set -- $d
        if alive "$1"; then echo "$2: running (pid $(cat "$1"))"; else echo "$2: stopped"; fi
    done
    if alive "$CTLD_PID"; then sinfo; squeue; fi
}

case "${1:-}" in
up) up ;;
down) down ;;
status) status ;;
*) die "usage: $0 up|down|status" ;;
esac
