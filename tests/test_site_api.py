"""The site as a hub and as an API: links from home, one paging scheme, strict query strings,
a true OpenAPI document, ISO timestamps, and route modules that never import the app.

The zoo and the client are test_site's fixtures (a module-scoped instance for this module).
"""

import ast
import datetime as dt
import re
import xml.etree.ElementTree as ET

import pytest
from conftest import CONTINUOUS, DISCRETE, ROOT, run_python
from test_site import client, zoo  # noqa: F401 - fixtures

SVG = "{http://www.w3.org/2000/svg}"
FILL = {"algorithm": "bc", "dataset": CONTINUOUS, "selector": "trial-1", "submission_id": "1",
        "result_id": "1"}
LISTS = {"/api/search": "rows", "/api/datasets": "datasets", "/api/algorithms": "algorithms",
         "/api/submissions": "submissions", "/api/results": "results"}


def _concrete(path: str) -> str:
    if path.endswith("/files/{name}"):
        path = path.replace("{name}", "config.json")
    if path.endswith("/videos/{name}"):
        path = path.replace("{name}", "episode-0.mp4")
    return re.sub(r"\{(\w+)\}", lambda m: FILL[m[1]], path)


def _routes(app):
    """Every APIRoute of the app, through included routers (FastAPI keeps those as branches)."""
    from fastapi.routing import APIRoute

    out, todo = [], [("", r) for r in app.routes]
    while todo:
        prefix, r = todo.pop(0)
        if isinstance(r, APIRoute):
            out.append((prefix + r.path, r.methods))
        elif hasattr(r, "original_router"):
            inner = prefix + (r.include_context.prefix or "")
            todo += [(inner, x) for x in r.original_router.routes]
    return out


# ---------------------------------------------------------------- the hub
def test_home_links_every_dataset_and_algorithm_and_each_strongest_baseline(client, zoo):  # noqa: F811
    import jumpstart_zoo as jz
    from jumpstart_zoo.analysis.scores import zoo_scores

    page = client.get("/").text
    listed = jz.list_policies(zoo=zoo, columns=["algorithm", "dataset"])
    for name in set(listed["dataset"]):
        assert f'<a href="/datasets/{name}">{name}</a>' in page, name
    for name in set(listed["algorithm"]):
        assert f'<a href="/algorithms/{name}">{name}</a>' in page, name
    scores = zoo_scores(zoo)
    data = client.get("/api/home").json()
    assert {d["dataset"] for d in data["datasets"]} == {CONTINUOUS, DISCRETE}
    for d in data["datasets"]:  # the strongest baseline: the best policy of the top-ranked algorithm
        mine = scores[scores["dataset"] == d["dataset"]].sort_values(["score", "algorithm"],
                                                                     ascending=[False, True])
        top = mine.iloc[0]["algorithm"]
        best = jz.Registry(zoo).resolve(f"{top}/{d['dataset']}/best")["policy_id"]
        assert d["strongest"]["policy_id"] == best and d["algorithms"][0] == top
        assert d["strongest"]["dataset_score"] == pytest.approx(mine.iloc[0]["score"])
        # one click from home to its page, and that page has its jz.load line
        assert f'<a class="strongest" href="{d["strongest"]["url"]}">{best}</a>' in page
        policy = client.get(d["strongest"]["url"]).text
        assert f'<pre id="load">import jumpstart_zoo as jz\npolicy = jz.load(&#34;{best}&#34;)</pre>' in policy
    assert client.get("/datasets").status_code == 200 and client.get("/algorithms").status_code == 200


def test_the_dataset_page_opens_with_its_ranking_in_the_plots_order(client):  # noqa: F811
    data = client.get(f"/api/datasets/{CONTINUOUS}").json()
    order = [r["algorithm"] for r in data["ranking"]]
    assert order == ["bc", "iql"] and [a["algorithm"] for a in data["algorithms"]] == order
    bc = data["ranking"][0]
    assert (bc["rank"], bc["n_trials"], bc["best"]["policy_id"], bc["p95_kind"]) == \
        (1, 5, f"bc/{CONTINUOUS}/trial-1", "trial")
    assert bc["dataset_score"] == pytest.approx(0.8)
    assert bc["score_ci"]["low"] <= bc["dataset_score"] <= bc["score_ci"]["high"]
    page = client.get(f"/datasets/{CONTINUOUS}").text
    body = page.split("<main>", 1)[1]
    assert body.index('<table id="ranking">') < body.index("<section")  # the ranking comes first
    sections = re.findall(r'<section class="algo" id="algo-(\w+)">', page)
    assert sections == order
    svg = client.get(data["trials_plot"]).content
    groups = [g.get("id")[len("trials-"):] for g in ET.fromstring(svg).iter(f"{SVG}g")
              if (g.get("id") or "").startswith("trials-")]
    assert groups == order


def test_algorithm_pages_rank_it_on_each_dataset(client):  # noqa: F811
    data = client.get("/api/algorithms/iql").json()
    assert data["policies"] == 3 and data["datasets"] == 1 and data["first_places"] == 0
    [row] = data["per_dataset"]
    assert (row["dataset"], row["rank"], row["of"], row["best"]["policy_id"]) == \
        (CONTINUOUS, 2, 2, f"iql/{CONTINUOUS}/trial-1")
    assert row["dataset_score"] == pytest.approx(0.6)
    page = client.get("/algorithms/iql").text
    assert "2 of 2" in page and f'href="/datasets/{CONTINUOUS}"' in page
    r = client.get("/api/algorithms/iqll")
    assert r.status_code == 404 and "valid: bc, iql" in r.json()["error"]["message"]


# ---------------------------------------------------------------- one paging scheme
@pytest.mark.parametrize("path, key", sorted(LISTS.items()))
def test_every_list_endpoint_pages_one_way(client, path, key):  # noqa: F811
    full = client.get(path, params={"per_page": 200}).json()
    assert set(full) >= {"total", "page", "per_page", "pages", key} and full["page"] == 1
    total = full["total"]
    assert len(full[key]) == min(total, 200)
    if total >= 2:
        second = client.get(path, params={"per_page": 1, "page": 2}).json()
        assert second["pages"] == total and second[key] == full[key][1:2]
    past = client.get(path, params={"per_page": 5, "page": total + 9}).json()
    assert past[key] == [] and past["total"] == total and past["pages"] == max(1, -(-total // 5))
    for bad in ({"per_page": 0}, {"per_page": 201}, {"page": 0}, {"limit": 10}, {"offset": 5}):
        r = client.get(path, params=bad)
        assert r.status_code == 422 and r.json()["error"]["type"] == "InvalidQuery", (bad, r.text)


# ---------------------------------------------------------------- strict query strings
def test_every_route_refuses_an_unknown_query_parameter(client):  # noqa: F811
    seen = 0
    for path, methods in _routes(client.app):
        for method in sorted(methods - {"HEAD"}):
            url = _concrete(path)
            r = client.request(method, url, params={"sortt": "score"})
            assert r.status_code == 422, (method, url, r.status_code, r.text[:300])
            if url.startswith(("/api/", "/plots/")):
                err = r.json()["error"]
                assert err["type"] == "InvalidQuery" and "invalid query parameter 'sortt'" in err["message"]
            else:
                assert "invalid query parameter" in r.text.replace("&#39;", "'")
            seen += 1
    assert seen >= 30
    r = client.get("/api/search?sortt=score")
    assert "did you mean 'sort'" in r.json()["error"]["message"]
    assert client.get("/api/home?group=collection").status_code == 200  # a declared one passes
    r = client.get("/api/analyze/recommend", params={"dataset": "hopper-medium", "obs_dim": "17"})
    assert r.status_code == 200  # features are read from the query string: declared by the route


# ---------------------------------------------------------------- the OpenAPI document
def test_openapi_has_a_model_for_every_response_and_the_real_error_shape(client):  # noqa: F811
    spec = client.get("/openapi.json").json()
    schemas = spec["components"]["schemas"]
    assert "HTTPValidationError" not in schemas and "ValidationError" not in schemas
    assert set(schemas["ErrorBody"]["properties"]) == {"error"}
    assert set(schemas["ErrorDetail"]["properties"]) == {"type", "message"}
    ops = [(p, m, op) for p, methods in spec["paths"].items() for m, op in methods.items()]
    assert len(ops) >= 18
    for path, method, op in ops:
        assert path.startswith("/api/"), path
        ok = [c for c in op["responses"] if c in ("200", "201")]
        assert ok, (path, method)
        for code in ok:
            schema = op["responses"][code]["content"]["application/json"]["schema"]
            assert "$ref" in schema, (path, method, code, schema)
        errors = [c for c in op["responses"] if c[0] in "45"]
        assert "422" in errors and "500" in errors, (path, method)
        for code in errors:
            ref = op["responses"][code]["content"]["application/json"]["schema"]["$ref"]
            assert ref.endswith("/ErrorBody"), (path, method, code)
    for path in ("/api/submissions", "/api/claimed-scores"):
        body = spec["paths"][path]["post"]["requestBody"]["content"]["multipart/form-data"]["schema"]
        assert body["required"] and all(body["properties"][k].get("description") for k in body["properties"])
    for part in ("model.safetensors", "config.json", "provenance.json"):
        assert part in spec["paths"]["/api/submissions"]["post"]["requestBody"]["content"][
            "multipart/form-data"]["schema"]["required"]
    assert {"401", "413", "429"} <= set(spec["paths"]["/api/submissions"]["post"]["responses"])
    flag = spec["paths"]["/api/results/{result_id}/flag"]["post"]["requestBody"]["content"]["application/json"]
    assert "reason" in flag["schema"]["properties"]
    for path in LISTS:
        names = {p["name"] for p in spec["paths"][path]["get"]["parameters"]}
        assert {"page", "per_page"} <= names and "limit" not in names, path
        ref = spec["paths"][path]["get"]["responses"]["200"]["content"]["application/json"]["schema"]["$ref"]
        assert {"total", "page", "per_page", "pages"} <= set(schemas[ref.rsplit("/", 1)[1]]["properties"])
    recommend = {p["name"] for p in spec["paths"]["/api/analyze/recommend"]["get"]["parameters"]}
    assert {"dataset", "source", "obs_dim", "reward_sparsity", "collection"} <= recommend
    docs = client.get("/docs").text
    assert "ErrorBody" in docs and "multipart/form-data" in docs and "PolicyBody" in docs


def test_responses_match_their_models_exactly(client):  # noqa: F811
    """Every field a view returns is declared: the strict models refuse an undeclared one."""
    from jumpstart_site import schemas

    for url, model in ((f"/api/policies/iql/{CONTINUOUS}/trial-1", schemas.PolicyBody),
                       (f"/api/datasets/{CONTINUOUS}", schemas.DatasetBody), ("/api/home", schemas.HomeBody),
                       ("/api/datasets", schemas.DatasetsPage), ("/api/algorithms/bc", schemas.AlgorithmBody),
                       ("/api/search?per_page=3", schemas.SearchBody)):
        body = client.get(url).json()
        assert model.model_validate(body).model_dump(by_alias=True, mode="json") == body, url


# ---------------------------------------------------------------- timestamps
def _stamps(doc, where=""):
    if isinstance(doc, dict):
        for k, v in doc.items():
            if isinstance(v, str) and (k.endswith("_at") or k == "created"):
                yield f"{where}.{k}", v
            else:
                yield from _stamps(v, f"{where}.{k}")
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            yield from _stamps(v, f"{where}[{i}]")


def test_every_timestamp_is_iso_8601_with_a_time_zone(client):  # noqa: F811
    from jumpstart_site.store.models import Tier, VerifiedResult

    site = client.app.state.site
    with site.sessions() as s, s.begin():  # a stored result: SQLite hands its time back without a zone
        s.add(VerifiedResult(algorithm="bc", dataset=CONTINUOUS, tier=Tier.CLAIMED, protocol_id="p-x",
                             normalized_score=0.5))
    found = []
    for url in ("/api/home", "/api/search?per_page=200", f"/api/policies/iql/{CONTINUOUS}/trial-1",
                f"/api/datasets/{CONTINUOUS}", "/api/results", "/api/submissions"):
        found += list(_stamps(client.get(url).json(), url))
    kinds = {where.rsplit(".", 1)[1] for where, _ in found}
    assert {"created_at"} <= kinds and len(found) > 10
    assert any(w.startswith("/api/results") for w, _ in found)
    for where, text in found:
        parsed = dt.datetime.fromisoformat(text)
        assert parsed.tzinfo is not None and parsed.utcoffset() is not None, (where, text)


# ---------------------------------------------------------------- no import circle
def test_route_modules_never_import_the_app():
    package = ROOT / "jumpstart_site"
    offenders = []
    for path in sorted(package.rglob("*.py")):
        if path.name in ("app.py", "__init__.py", "cli.py") and path.parent == package:
            continue
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom):
                target = ("." * node.level) + (node.module or "")
                names = {a.name for a in node.names}
                if target in (".app", "jumpstart_site.app") or (target in (".", "jumpstart_site")
                                                                 and "app" in names):
                    offenders.append(f"{path.relative_to(ROOT)}:{node.lineno}")
            elif isinstance(node, ast.Import) and any(a.name == "jumpstart_site.app" for a in node.names):
                offenders.append(f"{path.relative_to(ROOT)}:{node.lineno}")
    assert offenders == []
    code = ("import sys\n"
            "import jumpstart_site.routes, jumpstart_site.pages, jumpstart_site.analysis_routes\n"
            "import jumpstart_site.contrib_routes, jumpstart_site.media_routes\n"
            "assert 'jumpstart_site.app' not in sys.modules, 'a route module imported the app'\n"
            "import jumpstart_site.app\nprint('ok')")
    proc = run_python(code)
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", proc.stderr[-2000:]


def test_api_docs_state_the_scheme(client):  # noqa: F811
    docs = client.get("/docs").text
    assert "<code>page</code> and <code>per_page</code> in" in docs and "ISO 8601 with a time zone" in docs
