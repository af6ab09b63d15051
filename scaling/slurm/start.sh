#!/usr/bin/env bash
# A one-node Slurm on this machine, for trying the emitted job scripts
# (miniapp-sweep --emit slurm) and for the test that sbatch --wait's one:
# Debian's slurm-wlm and munge, started as root without systemd.
#
#   sudo scaling/slurm/start.sh          # installs slurm-wlm + munge if absent (apt)
#   sinfo; sbatch --wait job.sh          # then as usual
#   scaling/slurm/start.sh --stop        # stops what it started
#
# The node claims CPUS (default 8) CPUs whatever the machine has
# (SlurmdParameters=config_overrides), so an 8-rank job fits on 2 cores
# (oversubscribed). srun --mpi=pmi2 wires the mpich wheel's ranks.
# It never touches a Slurm it did not configure: with an /etc/slurm/slurm.conf
# that lacks its marker it does nothing. Exit 0 with a reason on stderr when it
# cannot start (not root, no apt, ...): callers (.ci/run) go on, the test skips.
set -uo pipefail
MARK="# miniapp-shadows one-node Slurm (scaling/slurm/start.sh)"
CONF=/etc/slurm/slurm.conf
CPUS=${CPUS:-8}
say() { echo "slurm/start.sh: $*" >&2; }

if [ "${1:-}" = "--stop" ]; then
  for p in slurmd slurmctld; do
    [ -f /run/miniapp-$p.pid ] && kill "$(cat /run/miniapp-$p.pid)" 2>/dev/null && rm -f /run/miniapp-$p.pid
  done
  [ -f /run/munge/munged.pid ] && grep -q "$MARK" $CONF 2>/dev/null && kill "$(cat /run/munge/munged.pid)" 2>/dev/null
  say "stopped"; exit 0
fi
if [ "$(id -u)" != 0 ]; then say "not root: cannot start Slurm here"; exit 0; fi
if [ -f $CONF ] && ! grep -q "$MARK" $CONF; then
  say "$CONF is not ours: leaving that Slurm alone"; exit 0
fi
if ! command -v slurmctld >/dev/null || ! command -v munged >/dev/null; then
  if command -v apt-get >/dev/null; then
    say "installing slurm-wlm and munge (apt-get)"
    (apt-get update -q && DEBIAN_FRONTEND=noninteractive apt-get install -y -q slurm-wlm munge) \
      > /tmp/miniapp-slurm-apt.log 2>&1 || { say "apt-get failed (see /tmp/miniapp-slurm-apt.log)"; exit 0; }
  else
    say "no slurm-wlm/munge and no apt-get"; exit 0
  fi
fi
host=$(hostname -s)
if sinfo -h -o %T 2>/dev/null | grep -qE '^(idle|mixed|allocated)'; then
  say "already running ($host)"; exit 0
fi

# munge: a key, then the daemon as the munge user
mkdir -p /etc/munge /var/lib/munge /var/log/munge /run/munge
if [ ! -s /etc/munge/munge.key ]; then
  dd if=/dev/urandom of=/etc/munge/munge.key bs=1 count=1024 status=none
fi
chown -R munge:munge /etc/munge /var/lib/munge /var/log/munge /run/munge
chmod 0700 /etc/munge /var/lib/munge /var/log/munge; chmod 0755 /run/munge
chmod 0400 /etc/munge/munge.key
if ! munge -n 2>/dev/null | unmunge >/dev/null 2>&1; then
  runuser -u munge -- /usr/sbin/munged --force || { say "munged did not start"; exit 0; }
  sleep 0.5
fi

mkdir -p /etc/slurm /var/spool/slurmctld /var/spool/slurmd /var/log/slurm
mem=$(awk '/MemTotal/ {print int($2/1024*0.8)}' /proc/meminfo)
cat > $CONF <<CONF
$MARK
ClusterName=miniapp
SlurmctldHost=$host
SlurmUser=root
AuthType=auth/munge
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SwitchType=switch/none
MpiDefault=none
SchedulerType=sched/backfill
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU
SlurmdParameters=config_overrides
ReturnToService=2
StateSaveLocation=/var/spool/slurmctld
SlurmdSpoolDir=/var/spool/slurmd
SlurmctldPidFile=/run/miniapp-slurmctld.pid
SlurmdPidFile=/run/miniapp-slurmd.pid
SlurmctldLogFile=/var/log/slurm/slurmctld.log
SlurmdLogFile=/var/log/slurm/slurmd.log
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
JobCompType=jobcomp/none
InactiveLimit=0
KillWait=5
MinJobAge=60
NodeName=$host CPUs=$CPUS RealMemory=$mem State=UNKNOWN
PartitionName=debug Nodes=ALL Default=YES MaxTime=INFINITE State=UP OverSubscribe=YES
CONF
rm -f /etc/slurm/cgroup.conf   # slurm 22.05 has no "disabled"; proctrack/linuxproc and task/none need none
/usr/sbin/slurmctld -i || { say "slurmctld did not start (see /var/log/slurm/slurmctld.log)"; exit 0; }
/usr/sbin/slurmd -b || { say "slurmd did not start (see /var/log/slurm/slurmd.log)"; exit 0; }
for i in $(seq 40); do
  if sinfo -h -o %T 2>/dev/null | grep -qE '^(idle|mixed)'; then
    say "one-node Slurm up: $host, $CPUS CPUs, partition debug"; exit 0
  fi
  [ "$i" = 10 ] && scontrol update nodename="$host" state=resume 2>/dev/null
  sleep 0.5
done
say "Slurm started but the node is not idle: $(sinfo -h -N -o '%N %T %E' 2>&1)"
exit 0
