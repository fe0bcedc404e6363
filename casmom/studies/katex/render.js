// Typeset the math that pymdownx.arithmatex (generic mode) leaves in the page: inline
// <span class="arithmatex">\(...\)</span> and display <div class="arithmatex">\[...\]</div>.
// casmom's documentation site and its study reports (casmom/studies/report.py) both use
// this file with the KaTeX vendored beside it, so math renders with no network.
// A formula KaTeX cannot parse is logged as a console error (the browser test fails on
// it) and shown in red in place.
(function () {
  "use strict";
  function strip(tex) {
    tex = tex.trim();
    const pairs = [["\\(", "\\)"], ["\\[", "\\]"], ["$$", "$$"], ["$", "$"]];
    for (const [open, close] of pairs) {
      if (tex.startsWith(open) && tex.endsWith(close) && tex.length >= open.length + close.length) {
        return tex.slice(open.length, tex.length - close.length);
      }
    }
    return tex;
  }
  function typeset(root) {
    for (const el of (root || document).querySelectorAll(".arithmatex:not([data-typeset])")) {
      const tex = strip(el.textContent);
      const options = { displayMode: el.tagName !== "SPAN", throwOnError: true };
      try {
        katex.render(tex, el, options);
      } catch (err) {
        console.error("KaTeX could not typeset " + JSON.stringify(tex) + ": " + err.message);
        katex.render(tex, el, { ...options, throwOnError: false });
      }
      el.dataset.typeset = "1";
    }
  }
  if (typeof document$ !== "undefined") {
    document$.subscribe(() => typeset()); // Material for MkDocs, also after instant navigation
  } else if (document.readyState === "loading") {
    document.addEventListener("DOMContentLoaded", () => typeset());
  } else {
    typeset();
  }
})();
