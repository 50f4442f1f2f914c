// Configuration editor generated from the config's JSON schema (pydantic's, with `unit`,
// `live_tunable` and the ge/le/gt/lt bounds): one field per value of the current document,
// checked in the browser before anything is sent.

/** Follow `$ref`s into `$defs`. */
function deref(root, node) {
  let n = node;
  const seen = new Set();
  while (n && n.$ref && !seen.has(n.$ref)) {
    seen.add(n.$ref);
    const name = n.$ref.replace(/^#\/\$defs\//, "");
    const { $ref, ...rest } = n;
    n = { ...root.$defs?.[name], ...rest };
  }
  return n ?? {};
}

/**
 * What a schema node means for the editor: the concrete schema for `value` (tagged unions
 * resolved by their discriminator), whether null is allowed, the union's choices, and the
 * metadata (unit, live, title, description) merged from the wrappers.
 */
export function resolve(root, node, value) {
  let n = deref(root, node);
  let nullable = false;
  const meta = {
    unit: n.unit, live: !!n.live_tunable, title: n.title, description: n.description, default: n.default,
  };
  if (Array.isArray(n.anyOf)) {
    const nonNull = n.anyOf.filter((a) => a.type !== "null");
    nullable = nonNull.length < n.anyOf.length;
    if (nonNull.length === 1) {
      const { anyOf, ...outer } = n;
      n = { ...deref(root, nonNull[0]), ...Object.fromEntries(Object.entries(outer).filter(([k]) => !["default", "title"].includes(k))) };
    }
  }
  let union = null;
  if (Array.isArray(n.oneOf) && n.discriminator) {
    const prop = n.discriminator.propertyName;
    const mapping = n.discriminator.mapping ?? {};
    union = { prop, choices: Object.keys(mapping), mapping };
    const tag = value && typeof value === "object" ? value[prop] : undefined;
    const target = tag != null && mapping[tag] ? { $ref: mapping[tag] } : n.oneOf[0];
    n = deref(root, target);
  }
  for (const k of ["unit", "title", "description"]) if (meta[k] == null && n[k] != null) meta[k] = n[k];
  if (n.live_tunable) meta.live = true;
  return { schema: n, nullable, union, meta };
}

/** Allowed range as text, e.g. "> 0 … ≤ 10". */
export function rangeText(s) {
  const lo = s.exclusiveMinimum != null ? `> ${s.exclusiveMinimum}` : s.minimum != null ? `≥ ${s.minimum}` : null;
  const hi = s.exclusiveMaximum != null ? `< ${s.exclusiveMaximum}` : s.maximum != null ? `≤ ${s.maximum}` : null;
  if (lo && hi) return `${lo}, ${hi}`;
  return lo ?? hi ?? "";
}

/** Check one scalar against its schema; returns [value, error or null]. */
export function checkScalar(s, raw, nullable) {
  const type = s.type;
  if (type === "number" || type === "integer") {
    const text = String(raw).trim();
    if (text === "") return nullable ? [null, null] : [null, "a value is required"];
    const v = Number(text);
    if (!Number.isFinite(v)) return [null, `not a number: ${text}`];
    if (type === "integer" && !Number.isInteger(v)) return [null, "must be a whole number"];
    if (s.minimum != null && v < s.minimum) return [null, `must be ≥ ${s.minimum}`];
    if (s.maximum != null && v > s.maximum) return [null, `must be ≤ ${s.maximum}`];
    if (s.exclusiveMinimum != null && v <= s.exclusiveMinimum) return [null, `must be > ${s.exclusiveMinimum}`];
    if (s.exclusiveMaximum != null && v >= s.exclusiveMaximum) return [null, `must be < ${s.exclusiveMaximum}`];
    if (Array.isArray(s.enum) && !s.enum.includes(v)) return [null, `one of ${s.enum.join(", ")}`];
    return [v, null];
  }
  if (type === "string") {
    const text = String(raw);
    if (text === "" && nullable) return [null, null];
    if (s.minLength != null && text.length < s.minLength) return [null, s.minLength === 1 ? "must not be empty" : `at least ${s.minLength} characters`];
    if (s.maxLength != null && text.length > s.maxLength) return [null, `at most ${s.maxLength} characters`];
    return [text, null];
  }
  return [raw, null];
}

/** Check a JSON-edited array (tuples, lists of pairs). */
function checkArray(root, s, text, nullable) {
  const t = text.trim();
  if (t === "") return nullable ? [null, null] : [null, "a value is required"];
  let v;
  try { v = JSON.parse(t); } catch { return [null, "not valid JSON, e.g. [[1, 2], [3, 4]]"]; }
  if (!Array.isArray(v)) return [null, "must be a list"];
  if (s.minItems != null && v.length < s.minItems) return [null, `at least ${s.minItems} items`];
  if (s.maxItems != null && v.length > s.maxItems) return [null, `at most ${s.maxItems} items`];
  const item = s.items ? deref(root, s.items) : null;
  if (item && item.type === "array" && Array.isArray(item.prefixItems)) {
    for (let i = 0; i < v.length; i++) {
      const e = v[i];
      if (!Array.isArray(e) || e.length !== item.prefixItems.length || !e.every((x) => typeof x === "number" && Number.isFinite(x))) {
        return [null, `item ${i} must be ${item.prefixItems.length} numbers`];
      }
    }
  } else if (item && (item.type === "number" || item.type === "integer")) {
    for (let i = 0; i < v.length; i++) {
      const [, err] = checkScalar(item, String(v[i]), false);
      if (err) return [null, `item ${i}: ${err}`];
    }
  }
  return [v, null];
}

/** Flatten to dotted paths: lists of scalars stay whole, lists of mappings index (as core.config.flatten). */
export function flatten(data, prefix = "", out = {}) {
  if (data && typeof data === "object" && !Array.isArray(data)) {
    for (const [k, v] of Object.entries(data)) flatten(v, prefix ? `${prefix}.${k}` : k, out);
  } else if (Array.isArray(data) && data.some((v) => v && typeof v === "object" && !Array.isArray(v))) {
    data.forEach((v, i) => flatten(v, `${prefix}[${i}]`, out));
  } else {
    out[prefix] = data;
  }
  return out;
}

export function diffDocuments(a, b) {
  const fa = flatten(a);
  const fb = flatten(b);
  const keys = [...new Set([...Object.keys(fa), ...Object.keys(fb)])].sort();
  const out = [];
  for (const k of keys) {
    const va = k in fa ? fa[k] : "<absent>";
    const vb = k in fb ? fb[k] : "<absent>";
    if (JSON.stringify(va) !== JSON.stringify(vb)) out.push({ path: k, a: va, b: vb });
  }
  return out;
}

function setAt(doc, path, value) {
  const parts = path.match(/[^.[\]]+/g);
  let o = doc;
  for (let i = 0; i < parts.length - 1; i++) {
    const k = /^\d+$/.test(parts[i]) ? Number(parts[i]) : parts[i];
    o = o[k];
  }
  const last = parts[parts.length - 1];
  o[/^\d+$/.test(last) ? Number(last) : last] = value;
}

function getAt(doc, path) {
  return path.match(/[^.[\]]+/g).reduce((o, k) => (o == null ? undefined : o[/^\d+$/.test(k) ? Number(k) : k]), doc);
}

/** Defaults for a fresh object of schema `s` (used when a tagged union's kind changes). */
function defaults(root, s, tagProp, tag) {
  const out = {};
  for (const [k, p] of Object.entries(s.properties ?? {})) {
    const r = resolve(root, p, undefined);
    if (k === tagProp) out[k] = tag;
    else if ("default" in p) out[k] = structuredClone(p.default);
    else if (r.schema.const !== undefined) out[k] = r.schema.const;
    else if (r.schema.type === "object" || r.schema.properties) out[k] = defaults(root, r.schema);
    else out[k] = null;
  }
  return out;
}

function el(tag, attrs = {}, ...children) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (v == null || v === false) continue;
    if (k === "class") e.className = v;
    else if (k === "text") e.textContent = v;
    else if (k.startsWith("data-")) e.setAttribute(k, v);
    else if (k in e && typeof v !== "string") e[k] = v;
    else e.setAttribute(k, v);
  }
  e.append(...children.filter((c) => c != null));
  return e;
}

function fmt(v) {
  if (v === null) return "null";
  if (v === undefined) return "<absent>";
  return typeof v === "string" ? v : JSON.stringify(v);
}

export class ConfigEditor {
  constructor(form, { onChange } = {}) {
    this.form = form;
    this.onChange = onChange;
    this.schema = null;
    this.original = null;
    this.doc = null;
    this.fields = new Map(); // path -> {input, error, wrapper, check}
  }

  load(schema, doc) {
    this.schema = schema;
    this.original = structuredClone(doc);
    this.doc = structuredClone(doc);
    this.render();
  }

  render() {
    this.fields.clear();
    const root = this.renderObject(this.schema, this.doc, "", "Document");
    this.form.replaceChildren(...root.children);
  }

  renderNode(node, value, path, name) {
    const r = resolve(this.schema, node, value);
    const s = r.schema;
    if (s.properties && value && typeof value === "object" && !Array.isArray(value)) {
      return this.renderObject(s, value, path, name, r);
    }
    if (value == null && (s.properties || r.union)) {
      return el("fieldset", { "data-field": path, disabled: true },
        el("legend", { text: `${name}: not set` }));
    }
    if (s.type === "array" && Array.isArray(value) && value.some((v) => v && typeof v === "object" && !Array.isArray(v))) {
      const fs = el("fieldset", { "data-field": path }, el("legend", { text: name }));
      const item = s.items ?? {};
      value.forEach((v, i) => fs.append(this.renderNode(item, v, `${path}[${i}]`, `${name} ${i + 1}`)));
      return fs;
    }
    return this.renderScalar(r, value, path, name);
  }

  renderObject(s, value, path, name, r = null) {
    const fs = el("fieldset", { "data-field": path || "(document)" });
    if (path) fs.append(el("legend", { text: name + (r?.meta.description ? ` — ${r.meta.description}` : "") }));
    const props = s.properties ?? {};
    for (const key of Object.keys(props)) {
      if (!(key in value)) continue;
      const childPath = path ? `${path}.${key}` : key;
      if (r?.union && key === r.union.prop) {
        fs.append(this.renderKind(r.union, value, childPath, path));
        continue;
      }
      fs.append(this.renderNode(props[key], value[key], childPath, key));
    }
    return fs;
  }

  renderKind(union, value, path, objectPath) {
    const select = el("select", { name: path, "data-testid": `cfg-${path}`, id: `cfg-${path}` });
    for (const c of union.choices) select.append(el("option", { value: c, text: c, selected: c === value[union.prop] }));
    select.addEventListener("change", () => {
      const fresh = defaults(this.schema, deref(this.schema, { $ref: union.mapping[select.value] }), union.prop, select.value);
      setAt(this.doc, objectPath, fresh);
      this.render();
      this.onChange?.();
    });
    const wrapper = el("label", { class: "field", "data-field": path },
      el("span", { class: "name", text: "kind" }), select, el("span", { class: "unit", text: "type" }), el("span", { class: "field-error" }));
    return wrapper;
  }

  renderScalar(r, value, path, name) {
    const s = r.schema;
    const unitParts = [];
    if (r.meta.unit && r.meta.unit !== "1") unitParts.push(r.meta.unit);
    const range = rangeText(s);
    if (range) unitParts.push(range);
    if (r.nullable) unitParts.push("empty = none");
    const error = el("span", { class: "field-error", "aria-live": "polite" });
    const id = `cfg-${path}`;
    let input;
    let read;
    let check;
    if (s.type === "boolean") {
      input = el("input", { type: "checkbox", checked: !!value });
      read = () => [input.checked, null];
    } else if (Array.isArray(s.enum) || s.const !== undefined) {
      const choices = s.enum ?? [s.const];
      input = el("select", {});
      if (r.nullable) input.append(el("option", { value: "", text: "(none)", selected: value == null }));
      choices.forEach((c, i) => input.append(el("option", { value: String(i), text: String(c), selected: c === value })));
      read = () => (input.value === "" ? [null, null] : [choices[Number(input.value)], null]);
    } else if (s.type === "array") {
      input = el("textarea", { rows: Math.min(6, Math.max(2, Array.isArray(value) ? value.length : 2)) });
      input.value = value == null ? "" : JSON.stringify(value);
      read = () => checkArray(this.schema, s, input.value, r.nullable);
    } else if (s.type === "number" || s.type === "integer") {
      input = el("input", { type: "text", inputmode: "decimal", autocomplete: "off", spellcheck: "false" });
      input.value = value == null ? "" : String(value);
      read = () => checkScalar(s, input.value, r.nullable);
    } else {
      input = el("input", { type: "text", autocomplete: "off", spellcheck: "false" });
      input.value = value == null ? "" : String(value);
      read = () => checkScalar({ type: "string", ...s }, input.value, r.nullable);
    }
    input.id = id;
    input.name = path;
    input.dataset.testid = id;
    input.setAttribute("aria-describedby", `${id}-err`);
    error.id = `${id}-err`;
    const label = el("span", { class: "name" }, name, r.meta.live ? el("span", { class: "live-badge", text: "live" }) : null,
      r.meta.description ? el("span", { class: "desc", text: r.meta.description }) : null);
    const wrapper = el("label", { class: "field", "data-field": path }, label, input,
      el("span", { class: "unit", text: unitParts.join(" · ") }), error);
    check = () => {
      const [v, err] = read();
      this.setError(path, err);
      if (!err) setAt(this.doc, path, v);
      wrapper.classList.toggle("changed", !err && JSON.stringify(getAt(this.original, path)) !== JSON.stringify(v));
      return !err;
    };
    input.addEventListener("input", () => { check(); this.onChange?.(); });
    input.addEventListener("change", () => { check(); this.onChange?.(); });
    this.fields.set(path, { input, error, wrapper, check });
    return wrapper;
  }

  setError(path, message) {
    const f = this.fields.get(path);
    if (!f) return false;
    f.error.textContent = message ?? "";
    if (message) f.input.setAttribute("aria-invalid", "true");
    else f.input.removeAttribute("aria-invalid");
    return true;
  }

  /** Re-check every field; returns the list of invalid paths. */
  validate() {
    const bad = [];
    for (const [path, f] of this.fields) if (!f.check()) bad.push(path);
    return bad;
  }

  changes() {
    return diffDocuments(this.original, this.doc);
  }

  /**
   * Put the server's field errors on their fields. Accepts `{path, message, allowed, unit}`
   * problems, FastAPI's `{loc, msg}` errors, or a string; returns what matched no field.
   */
  showServerErrors(detail) {
    const items = Array.isArray(detail) ? detail : detail?.problems ?? detail?.errors ?? [detail];
    const unmatched = [];
    for (const p of items) {
      if (!p || typeof p !== "object") { unmatched.push(String(p)); continue; }
      const msg = [p.message ?? p.msg, p.allowed ? `allowed ${p.allowed}` : null].filter(Boolean).join(", ");
      const path = p.path ?? this.pathFromLoc(p.loc ?? []);
      if (!(path && this.setError(path, `server: ${msg}`))) unmatched.push(path ? `${path}: ${msg}` : msg);
    }
    const first = items.map((p) => p?.path ?? this.pathFromLoc(p?.loc ?? [])).find((p) => this.fields.has(p));
    if (first) this.fields.get(first).input.scrollIntoView({ block: "center" });
    return unmatched;
  }

  /** A pydantic location (maybe with "body" and union tags) to a field path of the form. */
  pathFromLoc(loc) {
    let path = "";
    for (const part of loc) {
      if (part === "body") continue;
      const next = typeof part === "number" ? `${path}[${part}]` : path ? `${path}.${part}` : String(part);
      const known = [...this.fields.keys()].some((k) => k === next || k.startsWith(`${next}.`) || k.startsWith(`${next}[`));
      if (known) path = next;
    }
    return path;
  }

  document() {
    return structuredClone(this.doc);
  }

  revert() {
    this.doc = structuredClone(this.original);
    this.render();
  }
}

export function diffTable(changes, livePaths = null) {
  if (!changes.length) return el("p", { class: "hint", text: "No changes." });
  const table = el("table", { class: "table", "data-testid": "diff-table" },
    el("thead", {}, el("tr", {}, el("th", { text: "field" }), el("th", { text: "was" }), el("th", { text: "becomes" }))));
  const body = el("tbody");
  for (const c of changes) {
    const live = livePaths ? livePaths.has(c.path.replace(/\[\d+\]$/, "")) : null;
    body.append(el("tr", { "data-path": c.path },
      el("td", {}, c.path, live ? el("span", { class: "live-badge", text: "live" }) : null),
      el("td", { class: "diff-old", text: fmt(c.a) }),
      el("td", { class: "diff-new", text: fmt(c.b) })));
  }
  table.append(body);
  return table;
}

/** Paths of every live-tunable field in the schema (as core.config.live_tunable_paths). */
export function livePaths(root) {
  const out = new Set();
  const walk = (node, path, depth) => {
    if (depth > 12) return;
    const n = deref(root, node);
    if (n.live_tunable && path) out.add(path);
    const branches = [...(n.anyOf ?? []), ...(n.oneOf ?? [])];
    for (const b of branches) walk(b, path, depth + 1);
    for (const [k, p] of Object.entries(n.properties ?? {})) walk(p, path ? `${path}.${k}` : k, depth + 1);
  };
  walk(root, "", 0);
  return out;
}

export { el };
