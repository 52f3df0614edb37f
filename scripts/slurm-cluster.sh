#!/usr/bin/env bash
# A single-node Slurm cluster on this machine, for tests/grid_slurm.rs (the smoke grid
# submitted as sbatch arrays to a real scheduler). Debian's slurm-wlm and munge, installed
# with apt-get when slurmctld is missing; munged, slurmctld and slurmd run as root without
# systemd (each daemonises itself), with a slurm.conf written for this host.
#
#   bash scripts/slurm-cluster.sh start    # install if needed, start, wait for an idle node
#   bash scripts/slurm-cluster.sh status   # daemons, sinfo, squeue
#   bash scripts/slurm-cluster.sh stop     # stop the daemons (the state files are kept)
#
# `start` is idempotent: what runs with the right config is left alone; a changed slurm.conf
# restarts the Slurm daemons. Needs root. It will not overwrite a slurm.conf it did not
# write (a real cluster's). Logs: /var/log/slurm/, /var/log/munge/.
set -euo pipefail

CONF_DIR=/etc/slurm
CONF="$CONF_DIR/slurm.conf"
MARK="# Written by docir scripts/slurm-cluster.sh"
LOG_DIR=/var/log/slurm
CTLD_SPOOL=/var/spool/slurmctld
SLURMD_SPOOL=/var/spool/slurmd
CTLD_PID=/run/slurmctld.pid
SLURMD_PID=/run/slurmd.pid
MUNGE_KEY=/etc/munge/munge.key
MUNGE_SOCK_DIR=/run/munge
MUNGE_PID="$MUNGE_SOCK_DIR/munged.pid"
NODE="$(hostname -s)"
WAIT_S="${SLURM_CLUSTER_WAIT_S:-120}"

say() { echo "slurm-cluster: $*"; }
die() {
  echo "slurm-cluster: $*" >&2
  exit 1
}

need_root() {
  [ "$(id -u)" = 0 ] || die "needs root (it installs packages and runs slurmctld/slurmd as root)"
}

install_packages() {
  if command -v slurmctld >/dev/null && command -v slurmd >/dev/null \
    && command -v sbatch >/dev/null && command -v munged >/dev/null; then
    return
  fi
  command -v apt-get >/dev/null || die "slurmctld is missing and there is no apt-get to install slurm-wlm munge"
  say "installing slurm-wlm munge (apt-get)"
  export DEBIAN_FRONTEND=noninteractive
  # The package lists may be stale or absent: update once if the first try fails.
  if ! apt-get install -y -q --no-install-recommends slurm-wlm munge >/tmp/slurm-cluster-apt.log 2>&1; then
    apt-get update -q >>/tmp/slurm-cluster-apt.log 2>&1 || true
    apt-get install -y -q --no-install-recommends slurm-wlm munge >>/tmp/slurm-cluster-apt.log 2>&1 \
      || { tail -20 /tmp/slurm-cluster-apt.log >&2; die "apt-get install slurm-wlm munge failed"; }
  fi
  command -v slurmctld >/dev/null || die "slurm-wlm installed but slurmctld is not on PATH"
}

# A process that exists and is not a zombie: init here may be slow to reap a daemon that
# died (its parent), and kill -0 succeeds on a zombie.
alive() { # pid
  local st
  # /proc/PID/stat: pid (comm) state ... (our daemons' comm has no spaces).
  st="$(cut -d' ' -f3 "/proc/$1/stat" 2>/dev/null)" && [ -n "$st" ] && [ "$st" != Z ]
}

pid_alive() { # pidfile
  [ -s "$1" ] && alive "$(cat "$1")"
}

munge_ok() { munge -n 2>/dev/null | unmunge >/dev/null 2>&1; }

start_munge() {
  id munge >/dev/null 2>&1 || die "no munge user (the munge package creates it)"
  install -d -o munge -g munge -m 0700 /etc/munge /var/log/munge
  install -d -o munge -g munge -m 0711 /var/lib/munge
  install -d -o munge -g munge -m 0755 "$MUNGE_SOCK_DIR"
  if [ ! -s "$MUNGE_KEY" ]; then
    say "creating $MUNGE_KEY"
    if command -v mungekey >/dev/null; then
      mungekey --create --keyfile="$MUNGE_KEY" --force
    else
      dd if=/dev/urandom of="$MUNGE_KEY" bs=1 count=1024 status=none
    fi
  fi
  chown munge:munge "$MUNGE_KEY"
  chmod 0600 "$MUNGE_KEY"
  if munge_ok; then
    return
  fi
  if pid_alive "$MUNGE_PID"; then
    kill "$(cat "$MUNGE_PID")" || true
    sleep 1
  fi
  say "starting munged"
  # As the munge user, the way the service runs it (it refuses root-owned key files).
  runuser -u munge -- /usr/sbin/munged
  for _ in $(seq 50); do
    munge_ok && return
    sleep 0.1
  done
  die "munged started but munge -n | unmunge fails (see /var/log/munge/munged.log)"
}

# The node line: this host's CPUs (nproc) and topology (slurmd -C), and its memory from
# /proc/meminfo less a margin (5%, at least 256 MiB), so slurmd never finds less than the
# config says (it would drain the node for low RealMemory).
node_line() {
  local cpus mem_kib mem_mib margin topo
  cpus="$(nproc)"
  mem_kib="$(awk '/^MemTotal:/ {print $2}' /proc/meminfo)"
  mem_mib=$((mem_kib / 1024))
  margin=$((mem_mib / 20))
  [ "$margin" -ge 256 ] || margin=256
  topo="$(slurmd -C 2>/dev/null | head -1 \
    | grep -o 'CPUs=[0-9]* Boards=[0-9]* SocketsPerBoard=[0-9]* CoresPerSocket=[0-9]* ThreadsPerCore=[0-9]*' || true)"
  # Only trust slurmd's topology when it counts the CPUs nproc does (affinity masks).
  if [ -z "$topo" ] || [ "${topo%% *}" != "CPUs=$cpus" ]; then
    topo="CPUs=$cpus"
  fi
  echo "NodeName=$NODE NodeAddr=127.0.0.1 $topo RealMemory=$((mem_mib - margin)) State=UNKNOWN"
}

write_conf() { # -> prints "changed" when the file changed
  if [ -f "$CONF" ] && ! grep -qF "$MARK" "$CONF"; then
    die "$CONF exists and was not written by this script; not overwriting a real cluster's config"
  fi
  local tmp
  tmp="$(mktemp)"
  cat >"$tmp" <<EOF
$MARK for host $NODE: a single-node cluster for the tests.
ClusterName=docir
SlurmctldHost=$NODE(127.0.0.1)
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
CredType=cred/munge
MpiDefault=none
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
JobCompType=jobcomp/none
SchedulerType=sched/backfill
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
ReturnToService=2
StateSaveLocation=$CTLD_SPOOL
SlurmdSpoolDir=$SLURMD_SPOOL
SlurmctldPidFile=$CTLD_PID
SlurmdPidFile=$SLURMD_PID
SlurmctldLogFile=$LOG_DIR/slurmctld.log
SlurmdLogFile=$LOG_DIR/slurmd.log
SlurmctldPort=6817
SlurmdPort=6818
SlurmctldTimeout=30
SlurmdTimeout=60
InactiveLimit=0
MinJobAge=600
KillWait=10
Waittime=0
$(node_line)
PartitionName=debug Nodes=$NODE Default=YES MaxTime=INFINITE State=UP
EOF
  if [ -f "$CONF" ] && cmp -s "$tmp" "$CONF"; then
    rm -f "$tmp"
  else
    install -d -m 0755 "$CONF_DIR"
    install -m 0644 "$tmp" "$CONF"
    rm -f "$tmp"
    echo changed
  fi
}

stop_daemon() { # name pidfile
  local name="$1" pidfile="$2" pid
  pid_alive "$pidfile" || return 0
  pid="$(cat "$pidfile")"
  say "stopping $name ($pid)"
  kill "$pid" 2>/dev/null || true
  for _ in $(seq 100); do
    alive "$pid" || { rm -f "$pidfile"; return 0; }
    sleep 0.1
  done
  kill -9 "$pid" 2>/dev/null || true
  rm -f "$pidfile"
}

start_daemon() { # name pidfile
  local name="$1" pidfile="$2"
  if pid_alive "$pidfile"; then
    return
  fi
  say "starting $name"
  # Without -D each daemonises itself and writes its pid file.
  "/usr/sbin/$name" -f "$CONF" || die "$name failed to start (see $LOG_DIR/$name.log)"
  for _ in $(seq 100); do
    pid_alive "$pidfile" && return
    sleep 0.1
  done
  tail -20 "$LOG_DIR/$name.log" >&2 || true
  die "$name did not stay up (see $LOG_DIR/$name.log)"
}

# sinfo's short state: a trailing * (not responding: slurmd has not registered yet), ~ or #
# (powered down / powering up) means not ready.
node_state() { sinfo -h -N -n "$NODE" -o '%t' 2>/dev/null | head -1; }

wait_idle() {
  local end=$((SECONDS + WAIT_S)) state=""
  while [ "$SECONDS" -lt "$end" ]; do
    state="$(node_state || true)"
    case "$state" in
      idle | mix | alloc | comp)
        say "node $NODE is $state"
        return
        ;;
      down | drain | drng | fail)
        scontrol update nodename="$NODE" state=resume 2>/dev/null || true
        ;;
    esac
    sleep 1
  done
  scontrol show node "$NODE" >&2 || true
  die "node $NODE not idle after ${WAIT_S}s (state '${state:-unknown}'; see $LOG_DIR/)"
}

start() {
  need_root
  local t0=$SECONDS
  install_packages
  start_munge
  install -d -m 0755 "$LOG_DIR" "$CTLD_SPOOL" "$SLURMD_SPOOL"
  local changed
  changed="$(write_conf)"
  if [ "$changed" = changed ]; then
    say "wrote $CONF"
    stop_daemon slurmd "$SLURMD_PID"
    stop_daemon slurmctld "$CTLD_PID"
  fi
  start_daemon slurmctld "$CTLD_PID"
  for _ in $(seq 100); do
    scontrol ping >/dev/null 2>&1 && break
    sleep 0.1
  done
  start_daemon slurmd "$SLURMD_PID"
  wait_idle
  say "up in $((SECONDS - t0))s"
}

stop() {
  need_root
  stop_daemon slurmd "$SLURMD_PID"
  stop_daemon slurmctld "$CTLD_PID"
  if [ "${1:-}" = --munge ]; then
    stop_daemon munged "$MUNGE_PID"
  fi
}

status() {
  local rc=0 name pidfile
  for pair in "munged:$MUNGE_PID" "slurmctld:$CTLD_PID" "slurmd:$SLURMD_PID"; do
    name="${pair%%:*}"
    pidfile="${pair#*:}"
    if pid_alive "$pidfile"; then
      echo "$name: running ($(cat "$pidfile"))"
    else
      echo "$name: not running"
      rc=1
    fi
  done
  if [ "$rc" = 0 ]; then
    sinfo -N -l || rc=1
    squeue || rc=1
  fi
  return "$rc"
}

case "${1:-}" in
  start) start ;;
  stop) stop "${2:-}" ;;
  status) status ;;
  *) die "usage: $0 start | stop [--munge] | status" ;;
esac
