// The environment page follows the environment's events (EventSource on /api/events):
// each event becomes a line, and the remaking progress is read again.
(function () {
  "use strict";
  var live = document.getElementById("live");
  if (!live || !window.EventSource) { return; }
  var list = document.getElementById("live-events");
  var waiting = list.querySelector(".muted");
  function describe(type, body) {
    if (type === "octomap.revised") {
      return "New OctoMap revision " + body.revision.slice(0, 12) + " (" + body.change +
        (body.author ? " by " + body.author : "") +
        (body.changed_voxels !== null ? ", " + body.changed_voxels + " voxels changed" : "") +
        "); " + body.remaking + " maps to remake";
    }
    var changes = body.changes ? " (+" + body.changes.newly_occupied + " occupied, +" +
      body.changes.newly_free + " free, " + body.changes.now_unknown + " now unknown)" : "";
    if (type === "map.generated") {
      return "New " + body.kind + " map " + body.map.slice(0, 12) + changes;
    }
    return body.kind + " map " + body.map.slice(0, 12) + " superseded by " + body.superseded_by.slice(0, 12);
  }
  function refreshProgress() {
    fetch(live.dataset.remaking).then(function (answer) { return answer.json(); }).then(function (progress) {
      var parts = Object.keys(progress.counts).map(function (state) {
        return state + " " + progress.counts[state];
      });
      document.getElementById("remaking").textContent = "Maps being remade: " + parts.join(" · ");
    });
  }
  // The OctoMap, the maps and the history are read again from the page itself.
  function refreshParts() {
    fetch(window.location.href).then(function (answer) { return answer.text(); }).then(function (html) {
      var fresh = new DOMParser().parseFromString(html, "text/html");
      document.querySelectorAll(".live-part").forEach(function (part) {
        var replacement = fresh.getElementById(part.id);
        if (replacement) { part.replaceWith(replacement); }
      });
    });
  }
  var source = new EventSource(live.dataset.events);
  ["octomap.revised", "map.generated", "map.superseded"].forEach(function (type) {
    source.addEventListener(type, function (event) {
      if (waiting) { waiting.remove(); waiting = null; }
      var item = document.createElement("li");
      item.className = "event " + type.replace(".", "-");
      item.textContent = describe(type, JSON.parse(event.data));
      list.insertBefore(item, list.firstChild);
      refreshProgress();
      refreshParts();
    });
  });
}());
