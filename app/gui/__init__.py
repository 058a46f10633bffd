"""The desktop application: a Qt window over the headless engine in :mod:`core`.

Layout: :mod:`app.gui.viewmodel` holds all state and is the only module that
calls :mod:`core`; :mod:`app.gui.worker` runs every long job in a thread;
:mod:`app.gui.mainwindow` composes the canvas (:mod:`app.gui.canvas`) and the
panels (:mod:`app.gui.panels`); :mod:`app.gui.main` is the entry point.
"""
