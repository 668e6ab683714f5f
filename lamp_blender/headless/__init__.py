"""The add-on's headless tools, run from a checkout and never part of the extension zip (build leaves
this whole folder out): batch (text to motion into a .blend without Blender's interface), main_job
(`./lamp`) and build (the extension zip itself). They use the add-on's modules as `lamp_blender.*`;
nothing in the add-on imports them.
"""
