"""Host tools over the embedded runtime, torch-free like it: the runtime run on recorded input.

    drive    a video or a folder of frames through the driving runner (open loop): plans per frame,
             an annotated video, optionally a recorder dump
    explain  offline commentary of a recorder dump's frames (paper Sec. 4.5)
"""
