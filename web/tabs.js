// Side-panel tabs of the session page. Every element of the side panel (aside.side) with a
// `data-tab="name"` attribute belongs to the tab `name`; the tab bar (#side-tabs) is built from
// those attributes, so a new panel needs nothing else:
//
//     <div id="attitude-panel" data-tab="attitude" data-tab-title="attitude"></div>
//
// gets an "attitude" tab (data-tab-title is optional: the label of the button, default the name).
// `data-tab` may list several tabs ("view infer"); an element without data-tab is always shown,
// unless its `data-tab-hide` lists the current tab (the camera hides on the holds tab, whose
// panel has its own image). The tabs of the app come first, in ORDER, the others in document
// order. The chosen tab is remembered in localStorage ("ts.sideTab"); ?tab=NAME in the page URL
// opens that tab. Panels added later (a module that creates its div) get their tab too (a
// MutationObserver). On a switch a window "resize" event lets canvases re-measure, and the
// document gets a "ts:tab" event (detail: the tab name).

const ORDER = ["view", "infer", "labels", "holds", "rerun"];
const KEY = "ts.sideTab";

const tabsOf = (e) => (e.dataset.tab || "").split(/\s+/).filter(Boolean);

/** Build the tab bar `nav` for the panels in `side`; returns { show(name), current(), names() }. */
export function initTabs(side, nav, { initial = null } = {}) {
  let current = null, names = [];
  const stored = () => { try { return localStorage.getItem(KEY); } catch (_) { return null; } };

  function collect() {
    const found = [];
    const titles = {};
    for (const e of side.querySelectorAll("[data-tab]")) for (const n of tabsOf(e)) {
      if (!found.includes(n)) found.push(n);
      if (e.dataset.tabTitle && !titles[n]) titles[n] = e.dataset.tabTitle;
    }
    const ordered = [...ORDER.filter((n) => found.includes(n)), ...found.filter((n) => !ORDER.includes(n))];
    return { ordered, titles };
  }

  function render() {
    const { ordered, titles } = collect();
    if (ordered.join(" ") !== names.join(" ") || nav.children.length !== ordered.length) {
      names = ordered;
      nav.replaceChildren(...names.map((n) => {
        const b = document.createElement("button");
        b.type = "button"; b.className = "tab"; b.setAttribute("role", "tab");
        b.dataset.tabButton = n; b.textContent = titles[n] || n;
        b.addEventListener("click", () => show(n));
        return b;
      }));
    }
    if (!names.includes(current)) current = null;
    apply(current || pick());
  }

  function pick() {
    for (const n of [initial, stored(), ORDER[0]]) if (n && names.includes(n)) return n;
    return names[0] || null;
  }

  function apply(name) {
    const changed = name !== current;
    current = name;
    for (const b of nav.children) {
      const on = b.dataset.tabButton === name;
      b.classList.toggle("on", on); b.setAttribute("aria-selected", on ? "true" : "false");
    }
    for (const e of side.querySelectorAll("[data-tab], [data-tab-hide]")) {
      const hide = e.hasAttribute("data-tab") ? !tabsOf(e).includes(name)
        : (e.dataset.tabHide || "").split(/\s+/).includes(name);
      e.classList.toggle("tab-hidden", hide);
    }
    side.dataset.currentTab = name || "";
    if (changed) {
      window.dispatchEvent(new Event("resize"));
      document.dispatchEvent(new CustomEvent("ts:tab", { detail: name }));
    }
  }

  /** Show tab `name` (remembered); unknown names are ignored. */
  function show(name) {
    if (!names.includes(name)) return false;
    try { localStorage.setItem(KEY, name); } catch (_) { /* private mode: not remembered */ }
    apply(name);
    return true;
  }

  let queued = false;
  new MutationObserver((muts) => {
    const tabbed = (n) => n.nodeType === 1 && (n.matches("[data-tab], [data-tab-hide]") || n.querySelector("[data-tab], [data-tab-hide]"));
    if (queued || !muts.some((m) => m.type === "attributes" || [...m.addedNodes, ...m.removedNodes].some(tabbed))) return;
    queued = true;
    queueMicrotask(() => { queued = false; render(); });
  }).observe(side, { childList: true, subtree: true, attributes: true, attributeFilter: ["data-tab", "data-tab-title", "data-tab-hide"] });
  render();
  return { show, current: () => current, names: () => [...names] };
}
