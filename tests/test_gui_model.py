"""The Model field says which checkpoint a U-Net run will use: width, short hash, model card."""

import hashlib
import re

from gui_conftest import dialogs, settings, window  # noqa: F401
from PySide6.QtGui import QDesktopServices, QTextDocument

from core import pipeline
from core.network import load_checkpoint


def _shown(label) -> str:
    doc = QTextDocument()
    doc.setHtml(label.text())
    return doc.toPlainText()


def test_the_shipped_model_is_named_with_its_width_hash_and_card(qtbot, window, monkeypatch):
    vm, panel = window.vm, window.run_panel
    qtbot.waitUntil(lambda: vm.model_info is not None, timeout=10_000)
    loaded = load_checkpoint(pipeline.DEFAULT_MODEL)        # what a run will load
    text = _shown(panel.model)
    assert text.startswith("shipped default")
    assert f"base width {loaded.architecture['base_width']}" in text
    assert loaded.identity["sha256"][:12] in text
    assert loaded.identity["sha256"][:13] not in text        # the short hash, not the whole
    assert "model card" in text
    assert not panel.model_default.isEnabled()

    opened = []
    monkeypatch.setattr(QDesktopServices, "openUrl", lambda url: opened.append(url) or True)
    link = re.search(r"href='([^']+)'", panel.model.text()).group(1)
    panel.model.linkActivated.emit(link)
    (url,) = opened
    assert url.toLocalFile() == str(pipeline.DEFAULT_MODEL.parent / "MODEL_CARD.md")


def test_a_chosen_model_shows_its_file_width_and_hash(qtbot, window, dialogs, zero_model):
    vm, panel = window.vm, window.run_panel
    dialogs.files.append(str(zero_model))
    window.act_model.trigger()
    qtbot.waitUntil(lambda: vm.model_info is not None and vm.model_info.path == zero_model,
                    timeout=10_000)
    text = _shown(panel.model)
    digest = hashlib.sha256(zero_model.read_bytes()).hexdigest()
    assert text == f"zero.pt, base width 4, sha256 {digest[:12]}"
    assert panel.model_default.isEnabled()
    panel.model_default.click()
    assert vm.model is None
    qtbot.waitUntil(lambda: vm.model_info is not None and vm.model_info.shipped,
                    timeout=10_000)
    assert _shown(panel.model).startswith("shipped default")


def test_an_unusable_model_is_said_in_the_field_without_a_dialog(qtbot, window, dialogs,
                                                                 tmp_path):
    vm = window.vm
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    vm.set_model(junk)
    qtbot.waitUntil(lambda: vm.model_problem is not None, timeout=10_000)
    assert _shown(window.run_panel.model) == ("junk.pt is not a U-Net checkpoint written by "
                                               "subsidence")
    assert dialogs.kinds("critical") == []


def test_a_missing_default_model_is_said_at_once(qtbot, settings, dialogs, monkeypatch,
                                                 tmp_path):
    from gui_conftest import make_window

    monkeypatch.setattr(pipeline, "DEFAULT_MODEL", tmp_path / "missing.pt")
    w = make_window(qtbot, settings)
    try:
        assert "No default model is installed" in _shown(w.run_panel.model)
    finally:
        w.vm.shutdown()
