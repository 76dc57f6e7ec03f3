"""Rules for the rendered manifests that JSON schemas cannot express.

Run by validate.sh with the venv's python (PyYAML comes with
kubernetes-validate): `policy.py NAME=FILE...`, NAME one of base, gpu,
recipe. Prints the object counts; exits 1 listing every broken rule.
"""

import sys

import yaml

WORKLOADS = {"Deployment", "StatefulSet"}
PORTS = {  # component: (health, metrics)
    "coordinator": (50061, 9091),
    "learner": (50062, 9092),
    "actor": (50063, 9093),
}


def check_pod(name, obj, errors):
    where = f"{name}: {obj['kind']}/{obj['metadata']['name']}"
    template = obj["spec"]["template"]
    component = template["metadata"].get("labels", {}).get("app.kubernetes.io/component")
    if component not in PORTS:
        errors.append(f"{where}: pod template has no known app.kubernetes.io/component label")
        return
    health, metrics = PORTS[component]
    ann = template["metadata"].get("annotations", {})
    if ann.get("prometheus.io/scrape") != "true" or ann.get("prometheus.io/port") != str(metrics):
        errors.append(f"{where}: prometheus.io annotations missing or not port {metrics}")
    spec = template["spec"]
    psc = spec.get("securityContext", {})
    for key, want in (("runAsNonRoot", True), ("runAsUser", 10001), ("fsGroup", 10001)):
        if psc.get(key) != want:
            errors.append(f"{where}: pod securityContext.{key} is not {want!r}")
    if not 0 < spec.get("terminationGracePeriodSeconds", 30) <= 30:
        errors.append(f"{where}: terminationGracePeriodSeconds out of range")
    for c in spec["containers"]:
        cw = f"{where} container {c['name']}"
        res = c.get("resources", {})
        for kind in ("requests", "limits"):
            for r in ("cpu", "memory"):
                if r not in res.get(kind, {}):
                    errors.append(f"{cw}: no resources.{kind}.{r}")
        for probe in ("readinessProbe", "livenessProbe"):
            port = c.get(probe, {}).get("grpc", {}).get("port")
            if port != health:
                errors.append(f"{cw}: {probe} is not a gRPC probe on the health port {health}")
        if f"--health-listen=0.0.0.0:{health}" not in c.get("args", []):
            errors.append(f"{cw}: args lack --health-listen=0.0.0.0:{health}")
        sc = c.get("securityContext", {})
        if sc.get("allowPrivilegeEscalation") is not False:
            errors.append(f"{cw}: allowPrivilegeEscalation is not false")
        if sc.get("readOnlyRootFilesystem") is not True:
            errors.append(f"{cw}: readOnlyRootFilesystem is not true")
        if "ALL" not in sc.get("capabilities", {}).get("drop", []):
            errors.append(f"{cw}: capabilities do not drop ALL")
        mounts = {m["mountPath"]: m for m in c.get("volumeMounts", [])}
        if not mounts.get("/etc/preco", {}).get("readOnly"):
            errors.append(f"{cw}: the Secret is not mounted read-only at /etc/preco")
    return component


def check_gpu(objs, errors):
    learner = next((o for o in objs if o["kind"] == "StatefulSet" and o["metadata"]["name"] == "preco-learner"), None)
    if learner is None:
        errors.append("gpu: no StatefulSet/preco-learner")
        return
    spec = learner["spec"]["template"]["spec"]
    c = spec["containers"][0]
    if c.get("image") != "preco:cuda":
        errors.append(f"gpu: learner image is {c.get('image')!r}, not preco:cuda")
    if str(c.get("resources", {}).get("limits", {}).get("nvidia.com/gpu")) != "1":
        errors.append("gpu: learner limits lack nvidia.com/gpu: 1")
    if "--device=cuda" not in c.get("args", []):
        errors.append("gpu: learner args lack --device=cuda")
    if not any(t.get("key") == "nvidia.com/gpu" for t in spec.get("tolerations", [])):
        errors.append("gpu: learner has no nvidia.com/gpu toleration")
    for o in objs:
        if o["kind"] in WORKLOADS and o is not learner:
            for c in o["spec"]["template"]["spec"]["containers"]:
                if "nvidia.com/gpu" in c.get("resources", {}).get("limits", {}):
                    errors.append(f"gpu: {o['metadata']['name']} asks for a GPU too")


def check_recipe(objs, errors):
    for o in objs:
        if o["kind"] == "Secret":
            if any(v == "UkVQTEFDRS1NRS1zZWUtZGVwbG95LVJFQURNRQ==" for v in o.get("data", {}).values()):
                errors.append("recipe: the Secret still holds a base placeholder")
        if o["metadata"].get("namespace") != "preco":
            errors.append(f"recipe: {o['kind']}/{o['metadata']['name']} not in the overlay's namespace")


def main(argv):
    errors, counts = [], {}
    for arg in argv:
        name, _, path = arg.partition("=")
        with open(path) as f:
            objs = [o for o in yaml.safe_load_all(f) if o]
        counts[name] = len(objs)
        components = set()
        for o in objs:
            labels = o["metadata"].get("labels", {})
            if labels.get("app.kubernetes.io/name") != "preco":
                errors.append(f"{name}: {o['kind']}/{o['metadata']['name']} lacks app.kubernetes.io/name=preco")
            if o["kind"] in WORKLOADS:
                components.add(check_pod(name, o, errors))
        if components != set(PORTS):
            errors.append(f"{name}: workloads {sorted(map(str, components))}, want {sorted(PORTS)}")
        kinds = {o["kind"] for o in objs}
        for want in ("Secret", "ConfigMap", "Service", "PersistentVolumeClaim", "Deployment", "StatefulSet"):
            if want not in kinds:
                errors.append(f"{name}: no {want}")
        if name == "gpu":
            check_gpu(objs, errors)
        if name == "recipe":
            check_recipe(objs, errors)
    for e in errors:
        print(f"FAIL: policy: {e}", file=sys.stderr)
    total = sum(counts.values())
    detail = ", ".join(f"{n} {c}" for n, c in counts.items())
    print(f"{total} objects ({detail})")
    return 1 if errors else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
