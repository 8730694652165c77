"""FaceRelay Cinema 4D adapter: the only code in the plugin that imports ``c4d``.

- ``ids``: plugin and parameter IDs (mirrors res/description/tfacerelay.h);
- ``bridge``: the one receiver thread, the doorbell (SpecialEventAdd) and MessageData.CoreMessage;
- ``tag``: the TagData (Init / Execute / Message / buttons);
- ``sink``: resolves mapping targets to parameters and writes values;
- ``keys``: key writing and null creation on the main thread, in one undo step;
- ``plugin``: registration and PluginMessage (thread stop on reload / end of program).
"""
