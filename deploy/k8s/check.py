"""Checks deploy/k8s without a cluster: builds the base and every overlay with `kubectl kustomize`, validates
every object against the Kubernetes schemas (kubernetes-validate, strict: unknown fields are errors), checks
the pods' security settings, and checks that the objects agree with each other (selectors, named ports, the
autoscaler's target and metrics, the ServiceMonitor, prometheus-adapter's rules).

    python deploy/k8s/check.py [--kubectl PATH] [--kubernetes-version 1.30.0]

What must agree with the binary (flags, ports, probe paths, grace periods, metric names) is checked by
tests/deploy.rs, against the binary's own parser and a running server. Exit 0 when everything holds; otherwise
each problem is printed and the exit status is 1.
"""

import argparse
import os
import subprocess
import sys

import kubernetes_validate
import yaml

HERE = os.path.dirname(os.path.abspath(__file__))
# The Prometheus Operator's kind, which the Kubernetes schemas do not hold: checked by hand below.
CUSTOM_KINDS = {("monitoring.coreos.com/v1", "ServiceMonitor")}


def kustomize(kubectl, path):
    out = subprocess.run([kubectl, "kustomize", path], check=True, capture_output=True, text=True).stdout
    return [d for d in yaml.safe_load_all(out) if d]


def targets():
    yield "base", os.path.join(HERE, "base")
    overlays = os.path.join(HERE, "overlays")
    for name in sorted(os.listdir(overlays)):
        yield f"overlays/{name}", os.path.join(overlays, name)


def matches(selector, labels):
    return all(labels.get(k) == v for k, v in selector.items())


def check(name, objs, version, problems):
    def bad(msg):
        problems.append(f"{name}: {msg}")

    before = len(problems)

    by_kind = {}
    for o in objs:
        by_kind.setdefault(o["kind"], []).append(o)
        if (o["apiVersion"], o["kind"]) in CUSTOM_KINDS:
            continue
        try:
            kubernetes_validate.validate(o, version, strict=True)
        except kubernetes_validate.ValidationError as e:
            bad(f"{o['kind']}/{o['metadata']['name']}: {e.message} at {'.'.join(map(str, e.path))}")
        except kubernetes_validate.SchemaNotFoundError as e:
            bad(f"{o['kind']}: no schema: {e}")
    for kind in ["Deployment", "Service", "PodDisruptionBudget", "HorizontalPodAutoscaler", "ServiceMonitor"]:
        if kind not in by_kind:
            bad(f"no {kind}")
    # the checks below read what the schemas guarantee: only on objects that passed them
    if len(problems) > before:
        return

    (deploy,) = by_kind["Deployment"]
    pod = deploy["spec"]["template"]
    pod_labels = pod["metadata"]["labels"]
    spec = pod["spec"]
    if not matches(deploy["spec"]["selector"]["matchLabels"], pod_labels):
        bad("the Deployment's selector does not select its pods")
    if "replicas" in deploy["spec"]:
        bad("the Deployment sets replicas, which the autoscaler owns (each apply would reset it)")

    # security: non-root, read-only root filesystem, no privilege escalation, no capabilities, seccomp
    psc = spec.get("securityContext", {})
    if psc.get("runAsNonRoot") is not True or not psc.get("runAsUser"):
        bad("pods must run as a non-root user (runAsNonRoot, runAsUser)")
    if psc.get("seccompProfile", {}).get("type") != "RuntimeDefault":
        bad("pods need the RuntimeDefault seccomp profile")
    if spec.get("automountServiceAccountToken") is not False:
        bad("the planner needs no API token: automountServiceAccountToken must be false")
    ports = {}
    for c in spec["containers"]:
        sc = c.get("securityContext", {})
        if sc.get("readOnlyRootFilesystem") is not True:
            bad(f"container {c['name']}: readOnlyRootFilesystem must be true")
        if sc.get("allowPrivilegeEscalation") is not False:
            bad(f"container {c['name']}: allowPrivilegeEscalation must be false")
        if sc.get("privileged"):
            bad(f"container {c['name']}: privileged")
        if sc.get("capabilities", {}).get("drop") != ["ALL"]:
            bad(f"container {c['name']}: capabilities must drop ALL")
        for probe in ["startupProbe", "readinessProbe", "livenessProbe"]:
            if probe not in c:
                bad(f"container {c['name']}: no {probe}")
        res = c.get("resources", {})
        for part in ["requests", "limits"]:
            for r in ["cpu", "memory"]:
                if r not in res.get(part, {}):
                    bad(f"container {c['name']}: no {part}.{r}")
        if name != "base" and c["image"].endswith(":latest"):
            bad(f"container {c['name']}: an overlay pins its image (not :latest)")
        for p in c.get("ports", []):
            ports[p["name"]] = p["containerPort"]
        for probe in ["startupProbe", "readinessProbe", "livenessProbe"]:
            port = c.get(probe, {}).get("httpGet", {}).get("port")
            if isinstance(port, str) and port not in ports:
                bad(f"container {c['name']}: {probe} names port {port}, which the container does not have")

    # Services select the pods and name ports the container has
    services = {s["metadata"]["name"]: s for s in by_kind["Service"]}
    for s in services.values():
        if not matches(s["spec"]["selector"], pod_labels):
            bad(f"Service {s['metadata']['name']} does not select the planner pods")
        for p in s["spec"]["ports"]:
            t = p.get("targetPort")
            if isinstance(t, str) and t not in ports:
                bad(f"Service {s['metadata']['name']}: targetPort {t} is no container port")
    if not any(s["spec"].get("clusterIP") == "None" for s in services.values()):
        bad("no headless Service for client-side gRPC load balancing")

    for pdb in by_kind["PodDisruptionBudget"]:
        if not matches(pdb["spec"]["selector"]["matchLabels"], pod_labels):
            bad("the PodDisruptionBudget does not select the planner pods")

    (hpa,) = by_kind["HorizontalPodAutoscaler"]
    ref = hpa["spec"]["scaleTargetRef"]
    if (ref["kind"], ref["name"]) != ("Deployment", deploy["metadata"]["name"]):
        bad("the autoscaler does not scale the Deployment")
    if hpa["spec"].get("minReplicas", 1) < 2:
        bad("the autoscaler keeps fewer than 2 replicas (the PodDisruptionBudget then blocks every drain)")
    with open(os.path.join(HERE, "prometheus", "adapter-rules.yaml")) as f:
        served = {r["name"]["as"] for r in yaml.safe_load(f)["rules"]}
    for m in hpa["spec"]["metrics"]:
        if m["type"] != "Pods":
            bad(f"autoscaler metric of type {m['type']}: the planner's load is read per pod")
            continue
        if m["pods"]["metric"]["name"] not in served:
            bad(f"autoscaler metric {m['pods']['metric']['name']} is not served by prometheus-adapter's rules")

    for sm in by_kind["ServiceMonitor"]:
        sel = sm["spec"]["selector"]["matchLabels"]
        chosen = [s for s in services.values() if matches(sel, s["metadata"].get("labels", {}))]
        if not chosen:
            bad("the ServiceMonitor selects no Service")
        for e in sm["spec"]["endpoints"]:
            names = {p["name"] for s in chosen for p in s["spec"]["ports"]}
            if e["port"] not in names:
                bad(f"the ServiceMonitor scrapes port {e['port']}, which its Services do not have")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--kubectl", default=os.environ.get("KUBECTL", "kubectl"))
    ap.add_argument("--kubernetes-version", default="1.30.0")
    args = ap.parse_args()
    problems = []
    for name, path in targets():
        objs = kustomize(args.kubectl, path)
        before = len(problems)
        check(name, objs, args.kubernetes_version, problems)
        status = "ok" if len(problems) == before else "FAILED"
        print(f"{name}: {len(objs)} objects, {status}")
    for p in problems:
        print("  " + p, file=sys.stderr)
    sys.exit(1 if problems else 0)


if __name__ == "__main__":
    main()
