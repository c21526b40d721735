// The /api page: renders /openapi.json with the vendored Swagger UI (swagger-ui-dist), with
// no external requests (validatorUrl null) and no inline script or style (CSP). If the bundle
// cannot run, a small renderer lists the operations from the same document instead.

(function () {
  "use strict";
  var root = document.getElementById("swagger-ui");

  function problem(title, detail) {
    root.textContent = "";
    var box = document.createElement("div");
    box.className = "api-problem";
    box.setAttribute("role", "alert");
    var t = document.createElement("strong");
    t.textContent = title;
    var d = document.createElement("div");
    d.textContent = detail;
    box.appendChild(t);
    box.appendChild(d);
    root.appendChild(box);
  }

  function fallback() {
    fetch("/openapi.json").then(function (r) {
      if (!r.ok) throw new Error("GET /openapi.json answered " + r.status);
      return r.json();
    }).then(function (doc) {
      root.textContent = "";
      var wrap = document.createElement("div");
      wrap.className = "fallback";
      var h = document.createElement("h1");
      h.textContent = (doc.info && doc.info.title) + " " + (doc.info && doc.info.version);
      var p = document.createElement("p");
      p.textContent = (doc.info && doc.info.description) || "";
      wrap.appendChild(h);
      wrap.appendChild(p);
      Object.keys(doc.paths || {}).forEach(function (path) {
        var item = doc.paths[path];
        Object.keys(item).forEach(function (verb) {
          var op = item[verb];
          var d = document.createElement("details");
          d.className = "op";
          var s = document.createElement("summary");
          var v = document.createElement("span");
          v.className = "verb";
          v.textContent = verb;
          var pa = document.createElement("span");
          pa.className = "path";
          pa.textContent = path;
          s.appendChild(v);
          s.appendChild(pa);
          s.appendChild(document.createTextNode(" " + (op.summary || "")));
          var pre = document.createElement("pre");
          pre.textContent = JSON.stringify(op, null, 1);
          d.appendChild(s);
          d.appendChild(pre);
          wrap.appendChild(d);
        });
      });
      root.appendChild(wrap);
    }).catch(function (e) {
      problem("Cannot load the API document", e.message);
    });
  }

  if (typeof window.SwaggerUIBundle !== "function") {
    fallback();
    return;
  }
  try {
    window.ui = window.SwaggerUIBundle({
      url: "/openapi.json",
      dom_id: "#swagger-ui",
      deepLinking: true,
      validatorUrl: null,
      presets: [window.SwaggerUIBundle.presets.apis],
      layout: "BaseLayout",
      defaultModelsExpandDepth: 0,
      docExpansion: "list",
      tryItOutEnabled: false,
      supportedSubmitMethods: ["get", "post"],
      onComplete: function () { document.body.dataset.ready = "true"; }
    });
  } catch (e) {
    fallback();
  }
})();
