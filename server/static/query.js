// Progressive enhancement of the SPARQL page: syntax highlighting for the query box.
// Without JavaScript the page works as a plain form.
document.addEventListener("DOMContentLoaded", function () {
  var area = document.getElementById("query");
  if (!area || typeof CodeMirror === "undefined") return;
  var editor = CodeMirror.fromTextArea(area, { mode: "application/sparql-query", lineNumbers: true });
  document.querySelectorAll("a.example").forEach(function (link) {
    link.addEventListener("click", function (event) {
      event.preventDefault();
      editor.setValue(link.getAttribute("data-query"));
      editor.save();
      document.getElementById("query-form").submit();
    });
  });
});
