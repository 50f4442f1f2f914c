// DOM writes only when the shown value changes: a write of the same text still replaces the
// text node, and every replaced node costs the page a style, layout and paint pass. The
// panel's periodic updates go through these; each returns whether it wrote. (A class needs
// none: classList.toggle(name, on) leaves the list alone when it already agrees.)

/** Set `node`'s text when it differs. */
export function setText(node, text) {
  const t = String(text ?? "");
  if (!node || node.textContent === t) return false;
  node.textContent = t;
  return true;
}

/** Set `node.dataset[key]` when it differs. */
export function setData(node, key, value) {
  const v = String(value ?? "");
  if (!node || node.dataset[key] === v) return false;
  node.dataset[key] = v;
  return true;
}

/** Set an attribute (or remove it for null) when it differs. */
export function setAttr(node, name, value) {
  if (!node) return false;
  const v = value == null ? null : String(value);
  if (node.getAttribute(name) === v) return false;
  if (v == null) node.removeAttribute(name); else node.setAttribute(name, v);
  return true;
}

/** Set a boolean property (`hidden`, `disabled`) when it differs. */
export function setFlag(node, name, on) {
  const b = !!on;
  if (!node || node[name] === b) return false;
  node[name] = b;
  return true;
}

/** Set a string property (`title`, `value`) when it differs. */
export function setProp(node, name, value) {
  const v = String(value ?? "");
  if (!node || node[name] === v) return false;
  node[name] = v;
  return true;
}
