"""Checks every pod template in the manifests given against the "restricted" Pod Security
Standard (https://kubernetes.io/docs/concepts/security/pod-security-standards/, v1.30+), offline:
the baseline's host namespaces, privileged containers, capabilities, host paths and ports, and
the restricted profile's volume types, non-root, no privilege escalation, capabilities dropped
and a seccomp profile. Prints one line per violation and exits 1 if there is any.

Usage: python k8s_restricted.py FILE.yaml...
"""
import sys

import yaml

ALLOWED_VOLUMES = {"configMap", "csi", "downwardAPI", "emptyDir", "ephemeral",
                   "persistentVolumeClaim", "projected", "secret"}
SECCOMP_OK = {"RuntimeDefault", "Localhost"}


def pod_specs(doc):
    kind = doc.get("kind")
    spec = doc.get("spec") or {}
    if kind == "Pod":
        yield spec
    elif kind in {"Deployment", "StatefulSet", "DaemonSet", "ReplicaSet", "Job"}:
        yield spec["template"]["spec"]
    elif kind == "CronJob":
        yield spec["jobTemplate"]["spec"]["template"]["spec"]


def check(name, pod):
    bad = []
    psc = pod.get("securityContext") or {}
    for f in ("hostNetwork", "hostPID", "hostIPC"):
        if pod.get(f):
            bad.append(f"{f} is set")
    for v in pod.get("volumes") or []:
        types = set(v) - {"name"}
        if not types <= ALLOWED_VOLUMES:
            bad.append(f"volume {v['name']}: {sorted(types - ALLOWED_VOLUMES)} not allowed")
    if psc.get("runAsUser") == 0:
        bad.append("pod runAsUser is 0")
    pod_seccomp = (psc.get("seccompProfile") or {}).get("type")
    if pod_seccomp is not None and pod_seccomp not in SECCOMP_OK:
        bad.append(f"pod seccompProfile {pod_seccomp}")
    containers = (pod.get("initContainers") or []) + (pod.get("containers") or [])
    for c in containers:
        sc = c.get("securityContext") or {}
        who = f"container {c['name']}"
        if sc.get("privileged"):
            bad.append(f"{who}: privileged")
        if sc.get("allowPrivilegeEscalation") is not False:
            bad.append(f"{who}: allowPrivilegeEscalation is not false")
        caps = sc.get("capabilities") or {}
        if "ALL" not in (caps.get("drop") or []):
            bad.append(f"{who}: capabilities.drop lacks ALL")
        extra = set(caps.get("add") or []) - {"NET_BIND_SERVICE"}
        if extra:
            bad.append(f"{who}: adds capabilities {sorted(extra)}")
        if not (sc.get("runAsNonRoot", psc.get("runAsNonRoot")) is True):
            bad.append(f"{who}: runAsNonRoot is not true")
        if sc.get("runAsUser") == 0:
            bad.append(f"{who}: runAsUser is 0")
        seccomp = (sc.get("seccompProfile") or {}).get("type", pod_seccomp)
        if seccomp not in SECCOMP_OK:
            bad.append(f"{who}: no RuntimeDefault or Localhost seccompProfile")
        for p in c.get("ports") or []:
            if p.get("hostPort"):
                bad.append(f"{who}: hostPort {p['hostPort']}")
        if (sc.get("procMount") or "Default") != "Default":
            bad.append(f"{who}: procMount {sc['procMount']}")
    return [f"{name}: {b}" for b in bad]


def main(files):
    problems, pods = [], 0
    for f in files:
        with open(f) as fh:
            for doc in yaml.safe_load_all(fh):
                if not doc:
                    continue
                for pod in pod_specs(doc):
                    pods += 1
                    name = f"{f}: {doc['kind'].lower()}/{doc['metadata']['name']}"
                    problems += check(name, pod)
    for p in problems:
        print(p)
    print(f"{pods} pod templates checked, {len(problems)} violations")
    return 1 if problems or pods == 0 else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
