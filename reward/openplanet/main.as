// rtrl telemetry: serves the car's state to rtrl on 127.0.0.1:9000, one frame per game frame.
//
// Plain frame (what every client gets by default; the protocol of the reference system):
//   11 little-endian float32, no header: speed (m/s, the game's Speed as it is), distance
//   driven (m), position x, y, z (m, y up), input steer (-1..1), input gas (0..1), input
//   brake (0/1), finished (0/1), gear, rpm.
// Extended frame (sent instead once the client writes "RTRL" + uint32 1 after connecting):
//   "RTRL", uint32 version 1, the 11 floats with the speed in km/h, uint32 game time in
//   milliseconds: 56 bytes.
//
// API uses checked against working TrackMania 2020 plugins: tmrl's "TMRL grab data"
// (CSmScriptPlayer fields, the finish test through GameTerminals[0].UISequence_Current,
// Net::Socket Listen/CanRead/Accept/Write(MemoryBuffer)), Openplanet's NetworkTest example
// (Available, ReadRaw) and the info.toml of public plugins (meta keys, script.timeout).

const string HOST = "127.0.0.1";
const uint16 PORT = 9000;
const uint EXTENDED_VERSION = 1;

// Finished when the race UI shows the end of the run.
bool IsFinished(CTrackMania@ app)
{
    auto playground = cast<CSmArenaClient>(app.CurrentPlayground);
    if (playground is null || playground.GameTerminals.Length == 0) {
        return false;
    }
    auto sequence = playground.GameTerminals[0].UISequence_Current;
    return sequence == SGamePlaygroundUIConfig::EUISequence::Finish
        || sequence == SGamePlaygroundUIConfig::EUISequence::EndRound;
}

// The player's script API, or null when no map is being driven.
CSmScriptPlayer@ Player(CTrackMania@ app)
{
    auto playground = cast<CSmArenaClient>(app.CurrentPlayground);
    if (playground is null || playground.Arena is null || playground.Arena.Players.Length == 0) {
        return null;
    }
    return cast<CSmScriptPlayer>(playground.Arena.Players[0].ScriptAPI);
}

// Whether the client asked for extended frames: it writes the request right after connecting.
bool AsksForExtended(Net::Socket@ client)
{
    uint waited = 0;
    while (client.Available() < 8 && waited < 10) {
        yield();
        waited++;
    }
    if (client.Available() < 8) {
        return false;
    }
    string magic = client.ReadRaw(4);
    uint version = client.ReadUint32();
    return magic == "RTRL" && version == EXTENDED_VERSION;
}

void ServeClient(Net::Socket@ client)
{
    bool extended = AsksForExtended(client);
    print("rtrl: client connected" + (extended ? " (extended frames)" : ""));
    while (true) {
        auto app = cast<CTrackMania>(GetApp());
        auto player = Player(app);
        if (player !is null) {
            MemoryBuffer frame(0);
            if (extended) {
                frame.Write(uint8(0x52)); frame.Write(uint8(0x54));
                frame.Write(uint8(0x52)); frame.Write(uint8(0x4C));
                frame.Write(uint32(EXTENDED_VERSION));
            }
            frame.Write(float(extended ? player.Speed * 3.6f : player.Speed));
            frame.Write(float(player.Distance));
            frame.Write(float(player.Position.x));
            frame.Write(float(player.Position.y));
            frame.Write(float(player.Position.z));
            frame.Write(float(player.InputSteer));
            frame.Write(float(player.InputGasPedal));
            frame.Write(float(player.InputIsBraking ? 1.0f : 0.0f));
            frame.Write(float(IsFinished(app) ? 1.0f : 0.0f));
            frame.Write(float(player.EngineCurGear));
            frame.Write(float(player.EngineRpm));
            if (extended) {
                frame.Write(uint32(Time::Now));
            }
            frame.Seek(0, 0);
            if (!client.Write(frame)) {
                print("rtrl: client left");
                return;
            }
        }
        yield();
    }
}

void Main()
{
    while (true) {
        auto server = Net::Socket();
        if (!server.Listen(HOST, PORT)) {
            error("rtrl: cannot listen on " + HOST + ":" + PORT + " (is another plugin using it?)");
            sleep(5000);
            continue;
        }
        print("rtrl: waiting for a client on " + HOST + ":" + PORT);
        while (!server.CanRead()) {
            yield();
        }
        auto client = server.Accept();
        if (client !is null) {
            ServeClient(client);
            client.Close();
        }
        server.Close();
    }
}
