"""The controller's dashboard (29999) and script (30003) ports, the subset a CB3 speaks.

Dashboard (Universal Robots, "Dashboard server CB-Series, port 29999", 3.x): one welcome line
on connect, then one reply line per command line. Answered here: ``robotmode``,
``safetymode``, ``safetystatus``, ``programState``, ``PolyscopeVersion``, ``running``,
``unlock protective stop``, ``close safety popup``, ``stop``, ``quit``; any other command gets
the controller's "could not understand" line. The replies are the 3.x texts.

Script port (the realtime client interface, 30003): whatever a client sends is URScript; a
program is complete at a line ``end`` at the start of a line that closes the top-level
``def``. Each complete program is handed to ``on_program``. The port's 1108-byte state stream
to clients is not sent (``ur-rtde`` does not read it).
"""

import socket
import threading


def close_socket(sock):
    """Shut a socket down both ways and close it (a peer blocked in recv sees the end)."""
    try:
        sock.shutdown(socket.SHUT_RDWR)
    except OSError:
        pass
    sock.close()


class LineServer:
    """A loopback TCP server running ``serve(sock)`` for each client in its own thread."""

    def __init__(self, host, port, name):
        self.host, self.port, self.name = host, port, name
        self._listener = None
        self._clients = []
        self._lock = threading.Lock()
        self._running = False

    def start(self):
        self._listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._listener.bind((self.host, self.port))
        self._listener.listen(8)
        self._running = True
        threading.Thread(target=self._accept, name=self.name, daemon=True).start()

    def stop(self):
        self._running = False
        if self._listener is not None:
            try:
                # shutdown() wakes the accept() blocked on it; close() alone does not on
                # Linux, and the port would stay bound until one more client came.
                self._listener.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            self._listener.close()
        self.drop_clients()

    def drop_clients(self):
        with self._lock:
            clients, self._clients = self._clients, []
        for sock in clients:
            close_socket(sock)

    def _accept(self):
        while self._running:
            try:
                sock, _ = self._listener.accept()
            except OSError:
                return
            with self._lock:
                self._clients.append(sock)
            threading.Thread(target=self._run_client, args=(sock,), daemon=True).start()

    def _run_client(self, sock):
        try:
            self.serve(sock)
        except OSError:
            pass
        finally:
            with self._lock:
                if sock in self._clients:
                    self._clients.remove(sock)
            try:
                sock.close()
            except OSError:
                pass

    def serve(self, sock):
        raise NotImplementedError


class DashboardServer(LineServer):
    """Port 29999. ``controller`` supplies the modes and takes unlock requests."""

    def __init__(self, host, controller, port=29999):
        super().__init__(host, port, 'dashboard')
        self._controller = controller
        self.commands = []

    def serve(self, sock):
        sock.sendall(b'Connected: Universal Robots Dashboard Server\n')
        buffer = b''
        while self._running:
            chunk = sock.recv(4096)
            if not chunk:
                return
            buffer += chunk
            while b'\n' in buffer:
                line, buffer = buffer.split(b'\n', 1)
                command = line.decode(errors='replace').strip()
                self.commands.append(command)
                reply = self.reply(command)
                sock.sendall((reply + '\n').encode())
                if command == 'quit':
                    return

    def reply(self, command):
        c = self._controller
        lower = command.lower()
        if lower == 'robotmode':
            return f'Robotmode: {c.robot_mode_name()}'
        if lower in ('safetymode', 'safetystatus'):
            prefix = 'Safetymode' if lower == 'safetymode' else 'Safetystatus'
            return f'{prefix}: {c.safety_mode_name()}'
        if lower == 'programstate':
            return 'PLAYING rtde_control' if c.program_running() else 'STOPPED <unnamed>'
        if lower == 'running':
            return f'Program running: {str(c.program_running()).lower()}'
        if lower == 'polyscopeversion':
            return 'URSoftware 3.15.8.106339 (Mar 07 2024)'
        if lower == 'unlock protective stop':
            return ('Protective stop releasing' if c.unlock_protective_stop()
                    else 'Cannot unlock protective stop until 5s after occurrence. '
                         'Always inspect cause of protective stop before unlocking')
        if lower == 'close safety popup':
            return 'closing safety popup'
        if lower == 'stop':
            c.stop_program()
            return 'Stopped'
        if lower == 'quit':
            return 'Disconnected'
        return f"could not understand: '{command}'"


class ScriptServer(LineServer):
    """Port 30003: collects URScript programs and hands each whole one to ``on_program``."""

    def __init__(self, host, on_program, port=30003):
        super().__init__(host, port, 'script')
        self._on_program = on_program

    def serve(self, sock):
        text = ''
        while self._running:
            chunk = sock.recv(65536)
            if not chunk:
                break
            text += chunk.decode(errors='replace')
            text = self._take_programs(text)
        self._take_programs(text)

    def _take_programs(self, text):
        lines = text.split('\n')
        start = None
        for k, line in enumerate(lines):
            if start is None and line.startswith('def '):
                start = k
            elif start is not None and line.rstrip() == 'end':
                self._on_program('\n'.join(lines[start:k + 1]) + '\n')
                return self._take_programs('\n'.join(lines[k + 1:]))
        return text
