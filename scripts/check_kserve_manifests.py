"""Validates KServe resources in Kubernetes manifests against KServe's API as its own Python
SDK (PyPI `kserve`, the venv of scripts/test) defines it: the OpenAPI models generated from
the same Go types as KServe's CRDs. Strict: a field the API does not have, a value of the
wrong type, or a required field missing is an error naming the file, the resource and the
field's path. Kubernetes' own types inside (containers, volumes) are checked the same way
against the `kubernetes` client's models.

    python scripts/check_kserve_manifests.py deploy/k8s/*.yaml
"""

from __future__ import annotations

import re
import sys

import kubernetes.client.models as k8s_models
import yaml

import kserve.models as kserve_models

KINDS = {
    ("serving.kserve.io/v1beta1", "InferenceService"): "V1beta1InferenceService",
    ("serving.kserve.io/v1alpha1", "ServingRuntime"): "V1alpha1ServingRuntime",
    ("serving.kserve.io/v1alpha1", "ClusterServingRuntime"): "V1alpha1ClusterServingRuntime",
}
PRIMITIVES = {"str": (str,), "int": (int,), "bool": (bool,), "float": (int, float), "object": (object,)}
# Quantities ("1", 4, "48Gi") and times are strings or numbers in a manifest.
LOOSE = {"ResourceQuantity": (str, int, float), "datetime": (str,), "date": (str,)}


def model_class(name: str):
    for module in (kserve_models, k8s_models):
        cls = getattr(module, name, None)
        if cls is not None and hasattr(cls, "openapi_types"):
            return cls
    return None


def required(cls) -> set[str]:
    """The fields the generated model refuses to be built without: the kubernetes client's
    pydantic models say so of each field; the kserve models' setters raise on None."""
    fields = getattr(cls, "model_fields", None)
    if fields is not None:
        return {attr for attr, field in fields.items() if field.is_required() and attr in cls.attribute_map}
    names = set()
    for attr in cls.openapi_types:
        prop = getattr(cls, attr, None)
        setter = getattr(prop, "fset", None)
        source = getattr(setter, "__code__", None)
        if source is None:
            continue
        consts = " ".join(str(c) for c in source.co_consts if isinstance(c, str))
        if "must not be `None`" in consts:
            names.add(attr)
    return names


def check(value, type_name: str, path: str, errors: list[str]) -> None:
    if type_name in PRIMITIVES:
        kinds = PRIMITIVES[type_name]
        if type_name == "int" and isinstance(value, bool) or not isinstance(value, kinds):
            errors.append(f"{path}: {value!r} is not {type_name}")
        return
    if type_name in LOOSE:
        if not isinstance(value, LOOSE[type_name]) or isinstance(value, bool):
            errors.append(f"{path}: {value!r} is not a {type_name}")
        return
    # The kserve models write list[T] and dict(str, T); the kubernetes client List[T] and
    # Dict[str, T].
    inner = re.fullmatch(r"[lL]ist\[(.+)\]", type_name)
    if inner:
        if not isinstance(value, list):
            errors.append(f"{path}: expected a list")
            return
        for i, item in enumerate(value):
            check(item, inner.group(1), f"{path}[{i}]", errors)
        return
    inner = re.fullmatch(r"dict\(str, (.+)\)", type_name) or re.fullmatch(r"Dict\[str, (.+)\]", type_name)
    if inner:
        if not isinstance(value, dict):
            errors.append(f"{path}: expected a mapping")
            return
        for key, item in value.items():
            check(item, inner.group(1), f"{path}.{key}", errors)
        return
    cls = model_class(type_name)
    if cls is None:
        errors.append(f"{path}: no model {type_name} in the kserve or kubernetes SDK")
        return
    if not isinstance(value, dict):
        errors.append(f"{path}: expected a mapping ({type_name})")
        return
    by_json = {json_name: attr for attr, json_name in cls.attribute_map.items()}
    for key, item in value.items():
        attr = by_json.get(key)
        if attr is None:
            errors.append(f"{path}.{key}: {type_name} has no field {key!r}")
            continue
        check(item, cls.openapi_types[attr], f"{path}.{key}", errors)
    for attr in sorted(required(cls)):
        if cls.attribute_map[attr] not in value:
            errors.append(f"{path}: {type_name} requires {cls.attribute_map[attr]!r}")


def main(paths: list[str]) -> int:
    errors, checked = [], 0
    for path in paths:
        with open(path) as f:
            documents = [d for d in yaml.safe_load_all(f) if d]
        for doc in documents:
            model = KINDS.get((doc.get("apiVersion"), doc.get("kind")))
            if model is None:
                if str(doc.get("apiVersion", "")).startswith("serving.kserve.io/"):
                    errors.append(f"{path}: {doc.get('kind')} of {doc.get('apiVersion')}: not a kind this check knows")
                continue
            name = doc.get("metadata", {}).get("name", "?")
            found: list[str] = []
            check(doc, model, f"{doc['kind']}/{name}", found)
            errors.extend(f"{path}: {e}" for e in found)
            checked += 1
            if not found:
                print(f"{path}: {doc['kind']}/{name} matches KServe's API ({model})")
    for e in errors:
        print(e, file=sys.stderr)
    if checked == 0 and not errors:
        print("no KServe resource in the files given", file=sys.stderr)
        return 1
    return 1 if errors else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
