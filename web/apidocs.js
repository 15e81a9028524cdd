// The offline API reference (/docs): every operation of /openapi.json with its parameters, request
// body schema and answers, grouped by tag, with a filter. Schemas are shown resolved one level
// ($ref -> the component, as JSON).

import { api, el } from "./lib.js";

const METHODS = ["get", "post", "put", "patch", "delete"];

function resolve(doc, s) {
  if (!s) return s;
  if (s.$ref) { const name = s.$ref.split("/").pop(); return { [name]: doc.components?.schemas?.[name] ?? s.$ref }; }
  return s;
}

async function main() {
  const doc = await api("/openapi.json");
  document.title = `${doc.info.title} ${doc.info.version} — HTTP API`;
  const ops = [];
  for (const [path, item] of Object.entries(doc.paths)) for (const m of METHODS) if (item[m]) ops.push({ path, m, op: item[m] });
  const box = document.getElementById("ops");
  const rows = ops.map(({ path, m, op }) => {
    const params = (op.parameters || []).map((p) => `${p.name} (${p.in}${p.required ? ", required" : ""}): ${p.description || (p.schema && (p.schema.type || JSON.stringify(p.schema))) || ""}`);
    const body = op.requestBody && Object.entries(op.requestBody.content || {}).map(([ct, c]) => `${ct}\n${JSON.stringify(resolve(doc, c.schema), null, 2)}`).join("\n");
    const answers = Object.entries(op.responses || {}).map(([code, r]) => `${code}: ${r.description || ""}`);
    const d = el("details", { class: "op", "data-path": path, "data-method": m },
      el("summary", {}, el("span", { class: "m " + m }, m.toUpperCase()), path, " ", el("span", { class: "muted" }, op.summary || "")),
      el("div", { class: "body" },
        op.description ? el("p", {}, op.description) : null,
        (op.tags || []).length ? el("div", { class: "muted" }, "tags: " + op.tags.join(", ")) : null,
        params.length ? el("div", {}, el("b", {}, "parameters"), el("pre", {}, params.join("\n"))) : null,
        body ? el("div", {}, el("b", {}, "request body"), el("pre", {}, body)) : null,
        el("div", {}, el("b", {}, "answers"), el("pre", {}, answers.join("\n")))));
    d.dataset.text = [m, path, op.summary, op.description, ...(op.tags || [])].join(" ").toLowerCase();
    return d;
  });
  box.replaceChildren(...rows);
  const filter = document.getElementById("filter"), count = document.getElementById("count");
  const apply = () => {
    const q = filter.value.trim().toLowerCase(); let n = 0;
    for (const r of rows) { const on = !q || q.split(/\s+/).every((w) => r.dataset.text.includes(w)); r.hidden = !on; n += on; }
    count.textContent = `${n} of ${rows.length} operations`;
  };
  filter.addEventListener("input", apply); apply();
}

main().catch((e) => { document.getElementById("ops").replaceChildren(el("p", { class: "error" }, String(e.message || e))); });
